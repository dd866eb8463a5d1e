"""Dataset conversion between forcediff replay buffers and the formats of other projects.

``python -m forcediff.data.convert COMMAND ...`` (also installed as ``forcediff-convert``)::

    to-lerobot SRC.zarr DST_DIR      forcediff buffer -> LeRobotDataset v3.0 (:mod:`forcediff.data.lerobot`)
    from-lerobot SRC_DIR DST.zarr    LeRobotDataset v3.0 -> forcediff buffer
    from-dp SRC.zarr DST.zarr [--map KEY=SRC_KEY ...] [--zero-fill wrench] [--zero-fill tactile]
        a Diffusion Policy replay buffer (zarr v2) -> forcediff (:mod:`forcediff.data.diffusion_policy`)

The key and unit mapping of every format is tabulated in ``docs/interop.md``.
"""

from __future__ import annotations

import argparse
import sys

from forcediff.data.conversion import ConversionError, new_buffer
from forcediff.data.replay_buffer import ReplayBufferError
from forcediff.schema import SchemaError

__all__ = ["ConversionError", "build_parser", "main", "new_buffer"]
"""``ConversionError`` and ``new_buffer`` live in :mod:`forcediff.data.conversion` (shared by the
converters) and are re-exported here, where the command line's users find them."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m forcediff.data.convert", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    to = sub.add_parser("to-lerobot", help="forcediff buffer -> LeRobotDataset v3.0 folder")
    to.add_argument("src", help="forcediff replay buffer")
    to.add_argument("dst", help="new LeRobotDataset folder")
    to.add_argument("--crf", type=int, default=None, help="H.264 quality of the video (lower = better)")
    to.add_argument("--overwrite", action="store_true", help="replace an existing DST")
    fr = sub.add_parser("from-lerobot", help="LeRobotDataset v3.0 folder -> forcediff buffer")
    fr.add_argument("src", help="LeRobotDataset folder (meta/info.json, data/, videos/)")
    fr.add_argument("dst", help="new forcediff replay buffer")
    fr.add_argument("--overwrite", action="store_true", help="replace an existing DST")
    dp = sub.add_parser("from-dp", help="Diffusion Policy zarr v2 replay buffer -> forcediff buffer")
    dp.add_argument("src", help="Diffusion Policy buffer (data/<key>, meta/episode_ends)")
    dp.add_argument("dst", help="new forcediff replay buffer")
    dp.add_argument("--map", action="append", default=[], metavar="KEY=SRC_KEY",
                    help="schema key KEY comes from source key SRC_KEY (default: the same name)")
    dp.add_argument("--zero-fill", action="append", default=[], metavar="KEY",
                    help="write zeros for a maskable modality the source lacks (wrench, tactile)")
    dp.add_argument("--overwrite", action="store_true", help="replace an existing DST")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "to-lerobot":
            from forcediff.data.lerobot import VIDEO_CRF, export_lerobot

            info = export_lerobot(args.src, args.dst, overwrite=args.overwrite,
                                  crf=VIDEO_CRF if args.crf is None else args.crf)
            print(f"{args.dst}: {info['total_episodes']} episodes, {info['total_frames']} frames "
                  f"(LeRobotDataset {info['codebase_version']})")
        elif args.command == "from-lerobot":
            from forcediff.data.lerobot import import_lerobot

            buf = import_lerobot(args.src, args.dst, overwrite=args.overwrite)
            print(f"{args.dst}: {buf.n_episodes} episodes, {buf.n_steps} steps imported from {args.src}")
            buf.close()
        elif args.command == "from-dp":
            from forcediff.data.diffusion_policy import import_diffusion_policy, parse_mapping

            buf = import_diffusion_policy(args.src, args.dst, parse_mapping(args.map), args.zero_fill,
                                          overwrite=args.overwrite)
            print(f"{args.dst}: {buf.n_episodes} episodes, {buf.n_steps} steps imported from {args.src}")
            buf.close()
    except (ReplayBufferError, SchemaError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
