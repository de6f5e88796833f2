"""The one `key=value` parser of the small commands that are not Hydra apps (`map`,
`aggregate`, `synth`, `synth.example`, `eval.placements`, `training.predator`,
`registration.predator.features`): an unknown key, a bare word, a
repeated key or a missing required one is a usage error (exit 2, one line), never ignored."""

from __future__ import annotations

import sys

from .errors import RefobjError


class UsageError(RefobjError):
    """The command line cannot be used as it is."""


def parse_kv(argv: list[str] | None, known: dict[str, object], required: tuple[str, ...] = ()) -> dict[str, str]:
    """`key=value` words -> {key: value}, with `known`'s defaults filled in (None: no default).
    Keys outside `known` are refused, naming the close ones."""
    words = sys.argv[1:] if argv is None else list(argv)
    out: dict[str, str] = {}
    for w in words:
        if "=" not in w:
            raise UsageError(f"'{w}' is not key=value")
        key, value = w.split("=", 1)
        if key not in known:
            import difflib

            close = difflib.get_close_matches(key, list(known), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise UsageError(f"unknown key '{key}'{hint}; known: {', '.join(sorted(known))}")
        if key in out:
            raise UsageError(f"'{key}' given twice")
        out[key] = value
    missing = [k for k in required if k not in out]
    if missing:
        raise UsageError(f"missing {', '.join(f'{k}=' for k in missing)}")
    for k, v in known.items():
        if k not in out and v is not None:
            out[k] = str(v)
    return out


def as_int(args: dict[str, str], key: str) -> int:
    try:
        return int(args[key])
    except ValueError:
        raise UsageError(f"{key}={args[key]!r} is not an integer") from None


def as_float(args: dict[str, str], key: str) -> float:
    try:
        return float(args[key])
    except ValueError:
        raise UsageError(f"{key}={args[key]!r} is not a number") from None


def as_bool(args: dict[str, str], key: str) -> bool:
    v = args[key].strip().lower()
    if v in ("true", "1", "yes", "on"):
        return True
    if v in ("false", "0", "no", "off"):
        return False
    raise UsageError(f"{key}={args[key]!r} is not true or false")


def as_type_of(args: dict[str, str], key: str, default):
    """`args[key]` as the type of `default` (bool, int, float; anything else stays a string)."""
    if isinstance(default, bool):
        return as_bool(args, key)
    if isinstance(default, int):
        return as_int(args, key)
    if isinstance(default, float):
        return as_float(args, key)
    return args[key]


def run_command(prog: str, usage: str, body) -> int:
    """Run `body()`; our errors become `prog: error: ...` (plus the usage line for a usage
    error) and exit status 2."""
    try:
        return int(body() or 0)
    except UsageError as exc:
        print(f"{prog}: error: {exc}\nusage: {usage}", file=sys.stderr)
        return 2
    except RefobjError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
