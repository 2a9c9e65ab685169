"""Boxes fitted to the bodies their points show (pass ``fit_round``): round classes onto their
round body (``geometry.round_fit``), box classes onto their upper points' rectangle
(``geometry.box_fit.fit_footprint``). Table frame, metres.

Changes: ``box_table`` of each detection of a round class (``RCVModel.round_kinds``) whose fit is
trusted, and of a box class (``RCVModel.footprint_classes``) whose footprint fits; ``category`` of
a detection that is no box class but whose upper points fill a rectangle a box class's size wins
the vote with (``_revote_by_footprint``). With a scene, a fitted box completes its hidden sides
again (``complete``). Does nothing for tools, for a class without a shape in the catalogue, or
where a fit is refused. Measured (docs/rcv.md, step 11, ``eval-grasps --boxes rcv`` on seeds
101 / 202 / 303): RCV-box top-5 M x beta 0.448 / 0.521 / 0.541 without, 0.533 / 0.579 / 0.584
with the round fits; the box footprints and standing rings 0.592 / 0.603 / 0.613 -> 0.592 /
0.611 / 0.619; held out seed 996 objects >= 90 % visible 0.755 -> 0.765 with the re-vote.

Which fit a class gets comes from the catalogue (``round_kind``, ``shape_classes``); the model
takes them when it is loaded (``RCVModel._take_shapes``).
"""

from __future__ import annotations

from dataclasses import replace

from goalgrasp_data.errors import ConfigError


def round_kind(category) -> str | None:
    """The round body (``geometry.round_fit.ROUND_KINDS``) a catalogue entry's box is fitted to,
    or None: spheres an ellipsoid; cylinders a cylinder; a container a cylinder, or its rim when
    it is open at the top (with a handle, the rim at the box's body end); rings their outer wall
    (the inner one, seen through the hole, pulled a plain cylinder's circle inwards: seed 303
    tape top-5 M x beta 0.47 -> 0.43); curved bodies a bent tube (seed 101 cucumbers 0.41 ->
    0.84; a banana's arc is refused as too bent and keeps its box). None for a closed container
    with a handle, tools and boxes."""
    shape = str(category.shape_class)
    params = category.grasp if isinstance(getattr(category, "grasp", None), dict) else {}
    if shape == "sphere":
        return "ellipsoid"
    if shape == "cylinder":
        return "cylinder"
    if shape == "ring":
        return "ring"
    if shape == "curved":
        return "tube"
    if shape == "container":
        if params.get("handle"):
            return "handle_rim" if params.get("open_top") else None
        return "rim" if params.get("open_top") else "cylinder"
    return None


def _round_kinds(classes: list[str], catalogue) -> dict:
    """{class: ``round_kind``} for the model's ``classes`` that ``catalogue`` has and that are
    round ({} without a catalogue)."""
    if catalogue is None:
        return {}
    return {c: k for c in classes if c in catalogue.names() and (k := round_kind(catalogue[c])) is not None}


def _shape_classes(classes: list[str], catalogue, shape: str) -> set:
    """The model's ``classes`` that ``catalogue`` has with shape class ``shape`` (none without a
    catalogue)."""
    if catalogue is None:
        return set()
    return {c for c in classes if c in catalogue.names() and str(catalogue[c].shape_class) == shape}


def _default_catalogue():
    """The shipped catalogue, or None where it cannot be read."""
    from goalgrasp_data.synth.catalogue import load_catalogue

    try:
        return load_catalogue()
    except ConfigError:                              # pragma: no cover - the shipped catalogue
        return None


#: a lying cylinder's class is elongated when its mean length is this many times its diameter:
#: its fitted box then completes its length along the fitted axis (``fit_round``)
LYING_ELONGATED = 1.15


def _revote_by_footprint(box, points, votes, model) -> str | None:
    """The box class a detection of another class takes when its upper points fill a rectangle
    (``fit_footprint``) that the vote with that rectangle's size (``vote.class_scores``) gives to a
    box class, else None (the footprint fit follows in ``fit_round``). A small box standing on its
    end, 0.085 x 0.039 m, boxed 0.086 x 0.064 and classed as a jar, reads as the small box it is
    once its footprint is measured."""
    from goalgrasp_data.geometry.box_fit import fit_footprint
    from goalgrasp_data.rcv.passes.vote import voted_class

    fit, info = fit_footprint(box, points)
    if not info["fitted"]:
        return None
    best = voted_class(model, votes, fit.size)
    return best if best in model.footprint_classes else None


def fit_round(dets: list, ctx) -> list:
    """The pass: each lifted box fitted to the body its points show (``fit_body``), with
    ``ctx.scene`` (None: no completion). Returns a new list; a changed detection is a new one."""
    return [fit_body(d, ctx.model, ctx.scene, ctx.table_from_cam) for d in dets]


def fit_body(d, model, scene=None, table_from_cam=None):
    """One detection fitted (a new one where it changes, else ``d``). A box of a round class
    (``model.round_kinds``) goes onto the body its points show (``geometry.round_fit.fit_round_box``);
    a box whose fit is not trusted stays. With ``scene`` and ``table_from_cam`` (4, 4), a lying
    cylinder of an elongated class (``LYING_ELONGATED``) whose fitted length falls short of its
    class's grows along its fitted axis where the camera cannot see (``complete.complete_hidden``):
    a box as long as it is wide reads as an upright can to the grasp generator. A box of a box
    class (``model.footprint_classes``) turns to the rectangle of its upper points
    (``geometry.box_fit.fit_footprint``) and then completes its hidden sides again with
    ``scene``; so does a ring standing on its edge before its ring fit (its yaw)."""
    from goalgrasp_data.geometry.box_fit import fit_footprint
    from goalgrasp_data.geometry.round_fit import fit_round_box, round_axis
    from goalgrasp_data.rcv.passes.complete import complete_hidden, complete_to_class
    from goalgrasp_data.rcv.passes.vote import class_mean_sorted

    from goalgrasp_data.rcv.passes import boxed

    if not boxed(d) or model is None:                 # no box, or one the rule takes away
        return d
    box, cat, P = d.box_table, d.category, d.points_table
    if (cat not in model.footprint_classes and cat not in model.bar_classes
            and d.votes is not None and model.size_prior):
        cat = _revote_by_footprint(box, P, d.votes, model) or cat
    if cat in model.footprint_classes:
        box, info = fit_footprint(box, P)
        if info["fitted"] and scene is not None:
            box = complete_to_class(box, cat, model, scene, table_from_cam)
    kind = model.round_kinds.get(cat)
    axis = None
    if kind == "ring" and round_axis(box.size) != 2:
        # a ring standing on its edge: its upper points' rectangle gives the yaw the ring fit
        # keeps, and its axis stays the thinner horizontal side (a cut footprint can look round)
        box, axis = fit_footprint(box, P)[0], 1
    lying = None
    if kind == "cylinder" and cat in model.size_prior:
        # an elongated class's box as high as the class's diameter lies, however square its
        # footprint looks (a small can half hidden, boxed 0.066 x 0.061 of its 0.099 x 0.063)
        mean = class_mean_sorted(model, cat)
        h = box.size[2]
        if mean[0] >= LYING_ELONGATED * mean[1] and abs(h - mean[1]) < abs(h - mean[0]):
            lying = True
    if kind:
        box, info = fit_round_box(box, P, kind, _axis=axis, lying=lying)
        prior = model.size_prior.get(cat) if scene is not None else None
        if info.get("axis") is not None and prior is not None:
            mean = class_mean_sorted(model, cat)
            if mean[0] >= LYING_ELONGATED * mean[1]:
                a = info["axis"]
                box = complete_hidden(box, mean, scene, table_from_cam, order=[a, 1 - a, 2])
    if box is d.box_table and cat == d.category:
        return d
    return replace(d, box_table=box, category=cat)
