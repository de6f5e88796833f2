"""The package's Hydra configs. Importing it (Hydra does, to read them) registers the resolver
they use: `${refobj.leaf:PATH}`, a path's last component as a folder name."""

from __future__ import annotations

import re
from pathlib import PurePath

from omegaconf import OmegaConf


def leaf(value) -> str:
    """The last component of the path `value`, as one folder name: characters other than letters,
    digits, `.`, `_` and `-` become `_`, and a path with no name (`/`, `..`) is `scene`. The
    experiment's run folders are named with it, so `scene=../../x` or `scene=/data/room` stays
    under `work_dir`."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", PurePath(str(value)).name)
    return name if name.strip(".") else "scene"


if not OmegaConf.has_resolver("refobj.leaf"):
    OmegaConf.register_new_resolver("refobj.leaf", leaf)
