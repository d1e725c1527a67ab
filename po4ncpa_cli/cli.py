"""The ``po4ncpa`` console script: ``po4ncpa <subcommand> [hydra overrides and flags]``.

Each subcommand is its own Hydra application (config ``conf/<subcommand>.yaml``), so ``--help``,
``--cfg job``, ``-m`` (multirun) and shell completion work per subcommand. The overrides are
checked before Hydra starts, so a mistake gives one line naming the key and what is allowed,
exit status 2, and no traceback.
"""

from __future__ import annotations

import importlib
import sys
from typing import Callable, Optional, Sequence

from .config import CONF_MODULE, HYDRA_VERSION_BASE, ConfigError, compose

# subcommand -> (module providing ``run(cfg)``, one-line description)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "train": ("po4ncpa_cli.train", "train an agent (default PO4NCPA) by interacting with the simulation"),
    "evaluate": ("po4ncpa_cli.evaluate", "evaluate a trained run and the baselines: po4ncpa evaluate run=<dir>"),
    "report": ("po4ncpa_cli.report", "figures and report.md from a run or eval directory: po4ncpa report run=<dir>"),
    "inspect": ("po4ncpa_cli.inspection", "pupil, Lyot stop, PSFs, contrast and NCPA statistics before any training"),
}

EXIT_USAGE = 2


class UserError(RuntimeError):
    """A mistake of the user's (bad path, missing checkpoint, ...): one line, no traceback, exit 2."""


def usage() -> str:
    lines = ["usage: po4ncpa <subcommand> [overrides ...] [--help] [--cfg job] [-m]", "", "subcommands:"]
    lines += [f"  {name:<9} {desc}" for name, (_, desc) in SUBCOMMANDS.items()]
    lines += ["", "Examples:", "  po4ncpa train coronagraph=svc ncpa=dynamic", "  po4ncpa evaluate run=outputs/train/svc_static/<time>",
              "  po4ncpa train --help"]
    return "\n".join(lines)


def fail(message: str, code: int = EXIT_USAGE) -> None:
    print(f"po4ncpa: error: {message}", file=sys.stderr)
    sys.exit(code)


# Hydra flags after which the next argument is a value, not an override.
_FLAGS_WITH_VALUE = {"--config-path", "-cp", "--config-name", "-cn", "--config-dir", "-cd",
                     "--cfg", "-c", "--package", "-p", "--info", "-i", "--shell-completion", "-sc",
                     "--experimental-rerun"}
# Flags for which no job runs, so nothing needs validating.
_NO_JOB_FLAGS = {"--help", "-h", "--hydra-help", "--version", "--shell-completion", "-sc", "--info", "-i"}


def split_overrides(args: Sequence[str]) -> tuple[list[str], bool, bool]:
    """``(overrides, multirun, runs_a_job)`` from the arguments after the subcommand."""
    overrides, multirun, runs_job, skip = [], False, True, False
    for arg in args:
        if skip:
            skip = False
            continue
        if arg in _FLAGS_WITH_VALUE:
            skip = True
        if arg in _NO_JOB_FLAGS or arg.split("=")[0] in _NO_JOB_FLAGS:
            runs_job = False
        if arg in ("-m", "--multirun"):
            multirun = True
        elif not arg.startswith("-"):
            overrides.append(arg)
    return overrides, multirun, runs_job


def _expand_sweeps(overrides: list[str]) -> list[list[str]]:
    """One override list per value of each sweep (the others at their first value)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:
        raise ConfigError(str(exc).strip().splitlines()[0]) from None
    base, variants = [], []
    for i, ov in enumerate(parsed):
        if ov.is_sweep_override():
            values = list(ov.sweep_string_iterator())
            key = ov.get_key_element()
            base.append(f"{key}={values[0]}")
            variants += [(i, f"{key}={v}") for v in values[1:]]
        else:
            base.append(ov.input_line)
    out = [base]
    for i, line in variants:
        alt = list(base)
        alt[i] = line
        out.append(alt)
    return out


def check_overrides(config_name: str, overrides: list[str], multirun: bool) -> None:
    """Compose and validate as the job will; raises :class:`ConfigError` with one line."""
    for variant in (_expand_sweeps(overrides) if multirun else [overrides]):
        compose(config_name, variant, return_hydra_config=True)


def hydra_task(run: Callable) -> Callable:
    """Wrap ``run(cfg)`` so user mistakes inside a job exit with one line and status 2."""

    def task(cfg):
        try:
            return run(cfg)
        except (ConfigError, UserError) as exc:
            fail(str(exc))

    return task


def load_subcommand(sub: str):
    """The module behind a subcommand (imported only when a job runs)."""
    module_name = SUBCOMMANDS[sub][0]
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            raise UserError(f"'po4ncpa {sub}' is not implemented yet in this version") from None
        raise


def main(argv: Optional[Sequence[str]] = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in SUBCOMMANDS:
        if args and args[0] in ("-h", "--help"):
            print(usage())
            sys.exit(0)
        if args:
            print(f"po4ncpa: error: unknown subcommand {args[0]!r}; choose one of: {', '.join(SUBCOMMANDS)}", file=sys.stderr)
        print(usage(), file=sys.stderr)
        sys.exit(EXIT_USAGE)
    sub, rest = args[0], args[1:]
    overrides, multirun, runs_job = split_overrides(rest)
    if runs_job:
        try:
            check_overrides(sub, overrides, multirun)
        except ConfigError as exc:
            fail(str(exc))

    import hydra

    sys.argv = [f"po4ncpa {sub}"] + rest
    app = hydra.main(config_path=f"pkg://{CONF_MODULE}", config_name=sub, version_base=HYDRA_VERSION_BASE)(
        hydra_task(lambda cfg: load_subcommand(sub).run(cfg)))
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
