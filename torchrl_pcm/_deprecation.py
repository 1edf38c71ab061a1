"""Renamed keyword arguments, accepted for one release with a ``DeprecationWarning``."""

from __future__ import annotations

import functools
import warnings


def renamed_kwargs(**renames: str):
    """Decorator: accept each old keyword ``old=new`` as ``new``, warning that it is deprecated.

    Examples:
        >>> @renamed_kwargs(episodes="num_episodes")
        ... def run(num_episodes=1):
        ...     return num_episodes
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     run(episodes=3), caught[0].category.__name__
        (3, 'DeprecationWarning')
    """

    def decorate(func):
        name = func.__qualname__.removesuffix(".__init__")  # a class's __init__: the class name

        @functools.wraps(func)
        def wrapper(*args, **kwargs):
            for old, new in renames.items():
                if old not in kwargs:
                    continue
                if new in kwargs:
                    raise TypeError(f"{name}() got both {old}= (deprecated) and {new}=; pass only {new}=")
                warnings.warn(
                    f"{name}({old}=...) is deprecated and will be removed in the next release; "
                    f"use {new}=...",
                    DeprecationWarning,
                    stacklevel=2,
                )
                kwargs[new] = kwargs.pop(old)
            return func(*args, **kwargs)

        return wrapper

    return decorate
