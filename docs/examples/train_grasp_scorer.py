"""A training loop on a built dataset: a small grasp discriminator that predicts whether a
candidate grasp is analytically successful from the grasp expressed in its object's box frame
(so it transfers across scenes) and the box size. Accepted and rejected candidates both train it.

Run:  .venv/bin/python docs/examples/train_grasp_scorer.py smoke_ds [--epochs 5]
(build the dataset first: gg-data build-dataset --pipeline smoke --out smoke_ds)
"""

from __future__ import annotations

import argparse

import torch

from goalgrasp_data.dataset.loader import ObjectDataset, collate_ragged


def features(batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Per grasp: the grasp pose in the box frame (rotation 9 + position 3, metres), width,
    depth and the box size (3); label: analytic success (``grasps/quality/success``)."""
    xs, ys = [], []
    for b in range(len(batch["scene_id"])):
        P = batch["grasps/pose"][b].double()                     # cam_from_grasp (n, 4, 4)
        if len(P) == 0 or "quality/success" not in batch:
            continue
        table_from_cam = batch["table_from_cam"][b]
        R_box, c_box = batch["box_R"][b], batch["box_center"][b]   # table_from_box
        table_from_grasp = table_from_cam @ P
        R = R_box.T @ table_from_grasp[:, :3, :3]                   # box_from_grasp rotation
        t = (table_from_grasp[:, :3, 3] - c_box) @ R_box            # grasp point in the box frame
        size = batch["box_size"][b].expand(len(P), 3)
        x = torch.cat([R.reshape(-1, 9), t, batch["grasps/width"][b][:, None].double(),
                       batch["grasps/depth"][b][:, None].double(), size], dim=1)
        xs.append(x.float())
        ys.append(batch["quality/success"][b].float())
    if not xs:
        return torch.zeros(0, 17), torch.zeros(0)
    return torch.cat(xs), torch.cat(ys)


def train(dataset: str, epochs: int = 5, split=None, seed: int = 0, workers: int = 2) -> list[float]:
    """Train for ``epochs``; returns the mean training loss of each epoch."""
    torch.manual_seed(seed)
    data = ObjectDataset(dataset, split=split, accepted_only=False)    # rejected candidates too
    loader = torch.utils.data.DataLoader(data, batch_size=8, shuffle=True, num_workers=workers,
                                         collate_fn=collate_ragged, persistent_workers=workers > 0,
                                         generator=torch.Generator().manual_seed(seed))
    net = torch.nn.Sequential(torch.nn.Linear(17, 64), torch.nn.ReLU(), torch.nn.Linear(64, 64),
                              torch.nn.ReLU(), torch.nn.Linear(64, 1))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for epoch in range(epochs):
        total, count = 0.0, 0
        for batch in loader:
            x, y = features(batch)
            if len(x) == 0:
                continue
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(x)[:, 0], y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(x)
            count += len(x)
        losses.append(total / max(count, 1))
        print(f"epoch {epoch}: loss {losses[-1]:.4f} over {count} grasps")
    return losses


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--split", default=None)
    a = ap.parse_args()
    train(a.dataset, a.epochs, a.split)
