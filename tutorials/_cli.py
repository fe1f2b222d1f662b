"""The tutorials' command line: each tutorial's ``Args`` dataclass is its CLI (CleanRL style)."""
from __future__ import annotations

import argparse
import dataclasses


def parse_args(args_class, description: str | None = None):
    """Build ``--field-name`` flags from a dataclass's fields and defaults; return the filled instance."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(args_class):
        parser.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    return args_class(**vars(parser.parse_args()))
