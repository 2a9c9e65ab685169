"""The ``gg-data`` command line. Bodies stay short: parse, call the core, print or write.

One module per stage (``capture`` (import), ``synth``, ``plane``, ``rcv``, ``grasp``, ``dataset``,
``review``, ``xarm``, ``label``), each command registered on the group here; ``_common`` holds the conventions every
command follows (the README's "Conventions": ``--out``, ``--json``, ``--quiet``, exit codes,
deprecated spellings). Heavy libraries (open3d, trimesh, torch) are imported inside the
commands so ``gg-data --help`` is instant.
"""

from __future__ import annotations

import click

from goalgrasp_data import __version__
from goalgrasp_data.cli import capture, dataset, grasp, label, plane, rcv, review, synth, xarm


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="gg-data")
def main():
    """goalgrasp-data: target-oriented 6-DoF grasp data for your own objects, no grasp labels.

    \b
    Pipeline: capture (or synth) -> label 2D boxes -> train RCV -> build-dataset -> review.
    Start with built-in synthetic scenes:
      gg-data synth --out scenes --scenes 20 --seed 0
      gg-data info-scenes scenes
    """


for _cmd in (capture.import_cmd, synth.synth_cmd, synth.info_scenes_cmd, grasp.grasps_cmd, grasp.eval_grasps_cmd, rcv.rcv_group,
             dataset.build_dataset_cmd, dataset.validate_cmd, dataset.info_cmd, dataset.export_group,
             review.review_cmd, xarm.check_xarm_cmd, xarm.replay_xarm_cmd, label.label_cmd,
             label.label_export_cmd, label.label_import_cmd, plane.plane_cmd):
    main.add_command(_cmd)


if __name__ == "__main__":
    main()
