"""A training loop and its evaluation on a built dataset: a small grasp discriminator that
predicts whether a candidate grasp is analytically successful from the grasp expressed in its
object's box frame (so it transfers across scenes) and the box size. Accepted and rejected
candidates both train it.

- ``train`` uses only the splits it is given (default ``train``) and refuses ``test``: the test
  split is for ``evaluate`` alone. Features are standardised with the training set's mean and
  standard deviation, which are saved with the weights (``--out model.pt``, tensors only).
- ``evaluate`` scores a split the model never saw (build the dataset with ``splits.by: template``
  or ``category`` for unseen objects, docs/dataset.md "Splits") and prints: AUC over all
  candidates, per-object AUC (mean over objects with both labels), and top-5 success per object
  (mean success of the 5 best-ranked candidates) of the model against the pipeline's own ranking
  (accepted first, then score) and a random ranking, with 95 % bootstrap intervals over objects.

Run:  .venv/bin/python docs/examples/train_grasp_scorer.py DATASET --epochs 5 --out model.pt
      .venv/bin/python docs/examples/train_grasp_scorer.py DATASET --evaluate model.pt --split test
(build the dataset first: gg-data build-dataset --pipeline smoke --out smoke_ds)
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from goalgrasp_data.dataset.loader import ObjectDataset, collate_ragged

N_FEATURES = 17


def features(batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Per grasp: the grasp pose in the box frame (rotation 9 + position 3, metres; the loader's
    ``grasp_frame="object"``), width, depth and the box size (3); label: analytic success
    (``grasps/quality/success``)."""
    xs, ys = [], []
    for b in range(len(batch["scene_id"])):
        P = batch["grasps/pose"][b]                               # box_from_grasp (n, 4, 4)
        if len(P) == 0 or "quality/success" not in batch:
            continue
        size = batch["box_size"][b].float().expand(len(P), 3)
        x = torch.cat([P[:, :3, :3].reshape(-1, 9), P[:, :3, 3], batch["grasps/width"][b][:, None],
                       batch["grasps/depth"][b][:, None], size], dim=1)
        xs.append(x.float())
        ys.append(batch["quality/success"][b].float())
    if not xs:
        return torch.zeros(0, N_FEATURES), torch.zeros(0)
    return torch.cat(xs), torch.cat(ys)


def _splits(split) -> tuple[str, ...]:
    return (split,) if isinstance(split, str) else tuple(split)


def _net() -> torch.nn.Module:
    return torch.nn.Sequential(torch.nn.Linear(N_FEATURES, 64), torch.nn.ReLU(), torch.nn.Linear(64, 64),
                               torch.nn.ReLU(), torch.nn.Linear(64, 1))


def train(dataset: str, epochs: int = 5, split=("train",), seed: int = 0, workers: int = 2,
          out: str | None = None) -> list[float]:
    """Train for ``epochs`` on ``split`` (never ``test``); returns the mean training loss of each
    epoch. ``out``: save the model (weights, feature mean and std) there."""
    splits = _splits(split)
    if "test" in splits:
        raise ValueError("train: the test split is for evaluate only; train on train (and val)")
    torch.manual_seed(seed)
    data = ObjectDataset(dataset, split=splits, accepted_only=False, grasp_frame="object", seed=seed)
    if len(data) == 0:
        raise ValueError(f"train: no object in split {list(splits)} of {dataset}")
    loader = torch.utils.data.DataLoader(data, batch_size=8, shuffle=True, num_workers=workers,
                                         collate_fn=collate_ragged, generator=torch.Generator().manual_seed(seed))
    xs = [features(collate_ragged([data[i]]))[0] for i in range(len(data))]
    allx = torch.cat(xs) if xs else torch.zeros(0, N_FEATURES)
    mean, std = allx.mean(0), allx.std(0).clamp_min(1e-6)    # standardise with the training set's
    net = _net()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for epoch in range(epochs):
        data.set_epoch(epoch)                                   # workers start each epoch with it
        total, count = 0.0, 0
        for batch in loader:
            x, y = features(batch)
            if len(x) == 0:
                continue
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net((x - mean) / std)[:, 0], y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(x)
            count += len(x)
        losses.append(total / max(count, 1))
        print(f"epoch {epoch}: loss {losses[-1]:.4f} over {count} grasps")
    if out:
        torch.save({"state_dict": net.state_dict(), "mean": mean, "std": std}, out)
    return losses


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney, ties half); NaN unless both labels occur."""
    labels = np.asarray(labels, bool)
    n1, n0 = int(labels.sum()), int((~labels).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    order = np.argsort(scores, kind="stable")
    ranks = np.empty(len(scores))
    s = np.asarray(scores)[order]
    _, first, counts = np.unique(s, return_index=True, return_counts=True)     # ties: their mean rank
    avg = first + (counts - 1) / 2.0 + 1
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[labels].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _top(rank_score: np.ndarray, y: np.ndarray, k: int = 5) -> float:
    return float(y[np.argsort(-rank_score, kind="stable")[:k]].mean())


def evaluate(dataset: str, model: str, split="test", k: int = 5, bootstrap: int = 1000, seed: int = 0) -> dict:
    """The saved ``model`` on ``split``: AUC, per-object AUC, top-``k`` success of the model, the
    pipeline's ranking and a random ranking, the model minus each, with 95 % bootstrap intervals
    (objects resampled ``bootstrap`` times). Objects without a stored success label are skipped."""
    state = torch.load(model, weights_only=True)
    net = _net()
    net.load_state_dict(state["state_dict"])
    net.eval()
    data = ObjectDataset(dataset, split=_splits(split), accepted_only=False, grasp_frame="object", sort=True)
    rng = np.random.default_rng(seed)
    all_s, all_y, per_auc, top = [], [], [], {"model": [], "pipeline": [], "random": []}
    with torch.no_grad():
        for i in range(len(data)):
            item = collate_ragged([data[i]])
            x, y = features(item)
            if len(x) == 0:
                continue
            s = net((x - state["mean"]) / state["std"])[:, 0].numpy()
            y = y.numpy().astype(bool)
            all_s.append(s)
            all_y.append(y)
            per_auc.append(auc(s, y))
            accepted = item["grasps/filter_bits"][0].numpy() == 0
            # the pipeline's own order: accepted first, then by score (sort=True: best first)
            pipeline = accepted * 2.0 + np.linspace(1, 0, len(y), endpoint=False)
            top["model"].append(_top(s, y, k))
            top["pipeline"].append(_top(pipeline, y, k))
            top["random"].append(_top(rng.random(len(y)), y, k))
    if not all_s:
        raise ValueError(f"evaluate: no object with success labels in split {split!r} of {dataset}")
    T = {name: np.array(v) for name, v in top.items()}
    pa = np.array(per_auc)
    n = len(pa)
    idx = rng.integers(0, n, size=(bootstrap, n))               # bootstrap over objects, vectorised

    def interval(x: np.ndarray) -> list[float]:
        import warnings

        with warnings.catch_warnings():     # a draw of objects that all lack a per-object AUC (one
            warnings.simplefilter("ignore", RuntimeWarning)     # label only) has no mean: NaN, left out
            m = np.nanmean(x[idx], axis=1)
        return [float(np.nanpercentile(m, 2.5)), float(np.nanpercentile(m, 97.5))]

    res = {"split": split, "objects": n, "grasps": int(sum(len(y) for y in all_y)),
           "auc": auc(np.concatenate(all_s), np.concatenate(all_y)),
           "per_object_auc": float(np.nanmean(pa)) if np.isfinite(pa).any() else float("nan"),
           "per_object_auc_objects": int(np.isfinite(pa).sum()),
           "per_object_auc_ci": interval(pa) if np.isfinite(pa).any() else [float("nan")] * 2}
    for name, v in T.items():
        res[f"top{k}_{name}"] = float(v.mean())
        res[f"top{k}_{name}_ci"] = interval(v)
    for other in ("pipeline", "random"):
        d = T["model"] - T[other]
        res[f"top{k}_model_minus_{other}"] = float(d.mean())
        res[f"top{k}_model_minus_{other}_ci"] = interval(d)
    for key, v in res.items():
        print(f"{key}: {v}")
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--split", default=None, help="train: comma-separated splits (default train); "
                                                  "--evaluate: the split to score (default test)")
    ap.add_argument("--out", default=None, help="save the trained model here")
    ap.add_argument("--evaluate", default=None, metavar="MODEL", help="evaluate a saved model instead")
    a = ap.parse_args()
    if a.evaluate:
        evaluate(a.dataset, a.evaluate, a.split or "test")
    else:
        train(a.dataset, a.epochs, tuple((a.split or "train").split(",")), out=a.out)
