"""The Hydra apps' command lines checked before Hydra runs them, so that a bad override is bad
input like any other: exit status 2 and one line naming the override, with the nearest key or
option (Hydra itself prints a multi-line report and exits 1).

`run_app(prog, main, config_name)` parses the words with Hydra's own parser, composes the app's
configuration with them (each sweep of a `-m` run at its first value) and, when that fails,
prints `prog: error: ...` and exits 2; otherwise it calls the `@hydra.main` function `main`,
which parses the same words again and runs as it always did (`-m`, `--cfg`, `--help`,
`hydra.*` overrides and launchers included).
"""

from __future__ import annotations

import difflib
import re
import sys

from .errors import RefobjError, one_line

CONFIG_MODULE = "conceptgraphs_refobj.conf"


class OverrideError(RefobjError):
    """An override that Hydra cannot apply to the app's configuration."""


def _flat_keys(node, prefix: str = "") -> list[str]:
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            key = f"{prefix}{k}"
            out.append(key)
            out.extend(_flat_keys(v, key + "."))
    return out


def _initialize(config_dir: str | None):
    """Hydra's compose API on the package's configs, or on an app's own config folder."""
    from hydra import initialize_config_dir, initialize_config_module

    if config_dir is not None:
        return initialize_config_dir(config_dir=config_dir, version_base=None)
    return initialize_config_module(config_module=CONFIG_MODULE, version_base=None)


def _known_keys(config_name: str, overrides: list[str], config_dir: str | None = None) -> list[str]:
    """Every dotted key of the app's configuration composed with `overrides` (or, if they do not
    compose, with none), the `hydra.*` node included, and the app's config groups."""
    from hydra import compose
    from omegaconf import OmegaConf

    for attempt in (overrides, []):
        try:
            with _initialize(config_dir):
                cfg = compose(config_name=config_name, overrides=attempt, return_hydra_config=True)
            plain = OmegaConf.to_container(cfg, resolve=False)
            groups = list(plain.get("hydra", {}).get("runtime", {}).get("choices", {}) or {})
            return _flat_keys(plain) + [g for g in groups if not g.startswith("hydra/")]
        except Exception:  # noqa: BLE001 - fall back to the bare configuration
            continue
    return []


def nearest(word: str, choices: list[str]) -> str | None:
    """The choice closest to `word` (the whole dotted key, else its last part), or None."""
    close = difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    if close:
        return close[0]
    leaf = word.rsplit(".", 1)[-1]
    by_leaf: dict[str, str] = {}
    for c in choices:
        by_leaf.setdefault(c.rsplit(".", 1)[-1], c)
    close = difflib.get_close_matches(leaf, list(by_leaf), n=1, cutoff=0.75)
    return by_leaf[close[0]] if close else None


def _sweep_runs(overrides) -> list[dict[str, str]]:
    """The overrides as the runs of a sweep see them: every sweep at its first value, then each
    other value of each sweep in turn (the rest at their first), so that every value is checked
    once; a sweep that cannot be enumerated, such as an interval, is left to Hydra. Each run is
    {override line: as it was typed}."""
    values = []
    for o in overrides:
        if not o.is_sweep_override():
            values.append((o.input_line, [o.input_line]))
            continue
        try:
            lines = [f"{o.get_key_element()}={v}" for v in o.sweep_string_iterator()]
        except Exception:  # noqa: BLE001 - glob / interval sweeps: Hydra expands them itself
            continue
        if lines:
            values.append((o.input_line, lines))
    first = {lines[0]: typed for typed, lines in values}
    runs = [first]
    for i, (typed, lines) in enumerate(values):
        for line in lines[1:]:
            run = {}
            for j, (typed_j, lines_j) in enumerate(values):
                run[line if j == i else lines_j[0]] = typed_j
            runs.append(run)
    return runs


def _flag_errors(defaults, overrides, typed: dict[str, str]) -> None:
    """A value override of a key whose default is true or false must be a boolean: Hydra reads
    `absorb=off` or `overwrite=no` as the text 'off' / 'no', which Python takes for true."""
    from omegaconf import OmegaConf

    for o in overrides:                           # one run's: no sweeps left
        if o.is_delete() or o.is_add() or o.is_force_add():
            continue
        key = o.key_or_group
        default = OmegaConf.select(defaults, key, default=None, throw_on_missing=False,
                                   throw_on_resolution_failure=False)
        value = o.value()
        if value is None or (isinstance(value, str) and value.startswith("${")):
            continue                              # null (the default) or an interpolation the run resolves
        if isinstance(default, bool) and not isinstance(value, bool):
            raise OverrideError(f"{typed.get(o.input_line, o.input_line)}: {key} is true or false, "
                                f"not {value!r}")


def _culprit(message: str, overrides) -> object | None:
    """The override a composition error is about (the first quoted key that one of them sets)."""
    for quoted in re.findall(r"'([^']+)'", message):
        for o in overrides:
            if quoted in (o.key_or_group, o.input_line, o.get_key_element().lstrip("~+")):
                return o
    return None


def check_overrides(config_name: str, words: list[str], config_dir: str | None = None) -> None:
    """Raise OverrideError when Hydra could not compose `config_name` (of the package's configs, or
    of the folder `config_dir`) with the command line `words`."""
    from hydra._internal.utils import get_args_parser
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    args, _ = get_args_parser().parse_known_args(words)
    if any(getattr(args, k, None) for k in ("help", "hydra_help", "shell_completion", "info", "experimental_rerun",
                                           "config_path", "config_dir")):
        return                                   # Hydra's own options: nothing of ours to check
    name = args.config_name or config_name
    for word in args.overrides:
        if "=" not in word and not word.startswith("~"):          # `~key` deletes a key: no value
            raise OverrideError(f"'{word}' is not a key=value override (write {word}=VALUE)")
    try:
        parsed = OverridesParser.create().parse_overrides(args.overrides)
    except OverrideParseException as exc:
        raise OverrideError(f"cannot read the override: {one_line(exc)}") from None
    multirun = args.multirun or any(o.key_or_group == "hydra.mode" and not o.is_sweep_override()
                                    and str(o.value()).upper() == "MULTIRUN" for o in parsed)
    runs = _sweep_runs(parsed) if multirun else [{o.input_line: o.input_line for o in parsed}]
    for typed in runs:
        _check_run(name, typed, config_dir)


def _check_run(name: str, typed: dict[str, str], config_dir: str | None) -> None:
    """Compose `name` with one run's overrides ({line: as typed}); OverrideError naming the
    override when that fails or when a flag is given a word."""
    from hydra import compose
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import MissingConfigException

    lines = list(typed)
    parsed = OverridesParser.create().parse_overrides(lines)
    try:
        with _initialize(config_dir):
            cfg = compose(config_name=name, overrides=lines, return_hydra_config=True)
            groups = set((cfg.hydra.runtime.choices or {}).keys())
            chosen = [o.input_line for o in parsed if o.key_or_group.lstrip("+~") in groups]
            # the defaults of the keys given values: the configuration of the chosen groups alone
            defaults = compose(config_name=name, overrides=chosen, return_hydra_config=True) \
                if len(chosen) < len(parsed) else None
    except MissingConfigException as exc:
        options = list(getattr(exc, "options", None) or [])
        missing = str(getattr(exc, "missing_cfg_file", "") or "")
        group, _, choice = missing.rpartition("/")
        culprit = _culprit(str(exc), parsed) or next((o for o in parsed if o.key_or_group == group), None)
        where = f"{typed.get(culprit.input_line, culprit.input_line)}: " if culprit is not None else ""
        if options and choice:
            best = nearest(choice, options)
            as_typed = culprit.get_key_element().lstrip("~+") if culprit is not None else group
            hint = f" (did you mean '{as_typed}={best}'?)" if best else ""
            raise OverrideError(f"{where}no option '{choice}' in group '{group}'{hint}; "
                                f"options: {', '.join(sorted(options))}") from None
        raise OverrideError(f"{where}{one_line(exc)}") from None
    except Exception as exc:  # noqa: BLE001 - Hydra's composition and OmegaConf's merge errors
        text = one_line(exc)
        culprit = _culprit(str(exc), parsed)
        if culprit is None:
            raise OverrideError(text) from None
        key, shown = culprit.key_or_group, typed.get(culprit.input_line, culprit.input_line)
        known = _known_keys(name, [o.input_line for o in parsed if o is not culprit], config_dir)
        if known and key not in known and not culprit.is_add() and not culprit.is_force_add():
            best = nearest(key, known)
            hint = f" (did you mean '{best}'?)" if best else ""
            raise OverrideError(f"{shown}: no key '{key}' in the configuration{hint}") from None
        raise OverrideError(f"{shown}: {text}") from None
    if defaults is not None:
        _flag_errors(defaults, parsed, typed)


def run_app(prog: str, main, config_name: str, words: list[str] | None = None, config_dir: str | None = None) -> None:
    """Check the command line (`sys.argv[1:]`), exit 2 with one line if Hydra could not use it,
    else run the `@hydra.main` function `main`."""
    try:
        check_overrides(config_name, sys.argv[1:] if words is None else list(words), config_dir)
    except OverrideError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        sys.exit(2)
    main()
