"""The examples' command line: an ``Args`` dataclass at the top of each script becomes argparse.

``--field-name VALUE`` per field; booleans are ``--x/--no-x``; tuple fields take a repeatable
flag whose values replace the default; ``aliases`` are old flag names that still work.
"""

from __future__ import annotations

import argparse
import dataclasses


def arg(default, help: str, aliases: tuple[str, ...] = ()):
    """A dataclass field with a help string (and optional old flag names) for the command line."""
    return dataclasses.field(default=default, metadata={"help": help, "aliases": aliases})


def parse_args(cls, description: str, argv=None):
    """An instance of the dataclass ``cls`` from the command line."""
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(cls):
        flags = ["--" + f.name.replace("_", "-"), *f.metadata.get("aliases", ())]
        help_ = f.metadata["help"]
        if isinstance(f.default, bool):
            parser.add_argument(*flags, action=argparse.BooleanOptionalAction, default=f.default,
                                help=help_, dest=f.name)
        elif isinstance(f.default, tuple):
            parser.add_argument(*flags, action="append", help=f"{help_} (default: {list(f.default)})",
                                dest=f.name)
        else:
            parser.add_argument(*flags, type=type(f.default), default=f.default, help=help_,
                                dest=f.name)
    ns = vars(parser.parse_args(argv))
    for f in dataclasses.fields(cls):  # an unused repeatable flag keeps its default
        if isinstance(f.default, tuple):
            ns[f.name] = tuple(ns[f.name]) if ns[f.name] else f.default
    return cls(**ns)
