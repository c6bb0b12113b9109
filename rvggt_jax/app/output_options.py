"""The output options, one table: the parser's flags, the demo's defaults and
`OutputSettings` are all made from `OPTIONS`, and every default is the settings' own.

The known-intrinsics flags (--intrinsics, --intrinsics-file) are parsed into one
`KnownIntrinsics` by `commands`, so they are not in the table.
"""

import argparse
import dataclasses
from collections.abc import Callable

from rvggt_jax.app.run_spec import OutputSettings
from rvggt_jax.config import DEFAULT_CHUNK, LIVE_CHUNK

_DEFAULTS = {f.name: f.default for f in dataclasses.fields(OutputSettings)}
_THE_FIELDS = object()  # parser_default's "the field's own default"


@dataclasses.dataclass(frozen=True)
class OutputOption:
    """One flag and the `OutputSettings` field it sets.

    flag: the command-line flag ("--conf").
    field: the settings field ("conf_percentile"); its default is the flag's.
    help: the help text; "{default}" in it is the default, as `default_text` writes it.
    kind: "value" (takes a value of `type`), "switch" (present: True) or "off" (a --no-X
      switch: present sets the field False).
    type, choices: a value's type and its allowed values.
    default_text: how the help writes the default.
    parser_default: the parser's default where it differs from the field's (--chunk's
      is decided by the input's kind: `commands._options`).
    """

    flag: str
    field: str
    help: str
    kind: str = "value"
    type: Callable | None = None
    choices: tuple | None = None
    default_text: Callable[[object], str] = str
    parser_default: object = _THE_FIELDS

    @property
    def dest(self) -> str:
        return self.flag.removeprefix("--").replace("-", "_")

    @property
    def default(self):
        return _DEFAULTS[self.field]

    def add_to(self, group) -> None:
        text = self.help.format(default=self.default_text(self.default))
        if self.kind != "value":
            group.add_argument(self.flag, action="store_true", help=text)
            return
        default = self.default if self.parser_default is _THE_FIELDS else self.parser_default
        group.add_argument(self.flag, type=self.type, choices=self.choices, default=default, help=text)

    def setting(self, args: argparse.Namespace):
        """The field's value from parsed `args` (the default where the flag is absent)."""
        value = getattr(args, self.dest, None)
        if self.kind == "off":
            return not value if value is not None else self.default
        return self.default if value is None else value


OPTIONS: tuple[OutputOption, ...] = (
    OutputOption(
        "--chunk",
        "chunk",
        f"frames per compiled scan call (default {DEFAULT_CHUNK} for files: throughput; {LIVE_CHUNK} for a live "
        "source: each frame's outputs as soon as it is done)",
        type=int,
        parser_default=None,
    ),
    OutputOption(
        "--conf",
        "conf_percentile",
        "per frame, keep the points above this confidence percentile (default {default}; 0 keeps all)",
        type=float,
        default_text=lambda v: f"{v:g}",
    ),
    OutputOption("--voxel", "voxel", "voxel size for point downsampling (default off)", type=float),
    OutputOption(
        "--max-points",
        "max_points",
        "cap of the exported point cloud: a random subset of the kept points (default {default}; "
        "0 = no cap, host memory then grows with the video)",
        type=int,
        default_text=lambda v: f"{v:,}",
    ),
    OutputOption("--no-depth", "depth_maps", "do not write depth/", kind="off"),
    OutputOption(
        "--points",
        "points",
        "world points from the point head (pointmap, default) or the depth head unprojected with the camera",
        choices=("pointmap", "depth"),
    ),
    OutputOption(
        "--no-colmap-images",
        "colmap_images",
        "do not write the input frames into images/ (the COLMAP model and transforms.json then name absent files)",
        kind="off",
    ),
    OutputOption(
        "--colmap-text",
        "colmap_text",
        "write the COLMAP model (sparse/0/, and colmap/sparse/0/ for nerfstudio) as .txt files instead of "
        "COLMAP's binary .bin files",
        kind="switch",
    ),
    OutputOption(
        "--loop-gap",
        "loop_gap",
        "loops.json: a revisit's retrieved frame lies more than this many frames back (default {default})",
        type=int,
    ),
    OutputOption(
        "--loop-z",
        "loop_z",
        "loops.json: ... and its relevance stands this many std above the frame's mean relevance over every "
        "cached frame (default {default})",
        type=float,
        default_text=lambda v: f"{v:g}",
    ),
)


def add_output_options(group) -> None:
    for option in OPTIONS:
        option.add_to(group)


def parser_defaults() -> dict:
    """Every option's parsed value when its flag is absent (for a command that has no
    such flags, as the demo)."""
    return {o.dest: (False if o.kind != "value" else o.default) for o in OPTIONS}


def settings_from(args: argparse.Namespace, **given) -> OutputSettings:
    """The `OutputSettings` of parsed `args`; `given`: fields not in the table
    (the known intrinsics)."""
    return OutputSettings(**{o.field: o.setting(args) for o in OPTIONS}, **given)
