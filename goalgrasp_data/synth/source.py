"""The generator settings of a pipeline's synthetic source (``source: {kind: synth, ...}``),
shared by the dataset build and the physics replay, which regenerates a scene's meshes."""

from __future__ import annotations


def synth_config_of(src: dict):
    """The ``SynthConfig`` of a synthetic source. The mix is put in the generator's own order
    (single, multi, occluded, bin) whatever the order of the keys in the file, so a config read back
    from a dataset (stored with sorted keys) regenerates the same scenes."""
    from goalgrasp_data.synth.compose import MIXES, SynthConfig

    kw = {}
    if src.get("mix"):
        kw["mix"] = tuple((k, float(src["mix"][k])) for k in MIXES if k in src["mix"])
    if src.get("multi_objects"):
        kw["multi_objects"] = tuple(int(x) for x in src["multi_objects"])
    if src.get("camera"):
        kw["camera_pose"] = str(src["camera"])
    if src.get("clutter"):
        kw["clutter"] = True
    if src.get("room") is not None:
        from goalgrasp_data.synth.rooms import room_config_of

        kw["room"] = room_config_of(src["room"])
    try:
        return SynthConfig(**kw)
    except ValueError as e:                            # e.g. clutter with the room kinds
        from goalgrasp_data.errors import ConfigError

        raise ConfigError(f"source: {e}") from None
