"""The ``po4ncpa`` console script: ``po4ncpa <subcommand> [hydra overrides and flags]``.

Each subcommand is its own Hydra application (config ``conf/<subcommand>.yaml``), so ``--help``,
``--cfg job`` and ``-m`` (multirun) work per subcommand (Hydra's shell completion does not: one
line says so). The overrides are
checked before Hydra starts, so a mistake gives one line naming the key and what is allowed,
exit status 2, and no traceback.
"""

from __future__ import annotations

import itertools
import os
import sys
from typing import Callable, Optional, Sequence

from .commands import subcommand_checks
from .config.budget import check_memory
from .config.limits import MAX_JOBS
from .config.compose import (CONF_MODULE, HYDRA_VERSION_BASE, LOCAL_CONF_ENV, agent_config, close_key, compose,
                             unapplied_site_default, with_local_searchpath)
from .errors import (EXIT_FAILURE, EXIT_INTERRUPT, EXIT_USAGE, INTERRUPTED, ConfigError, UserError, exit_on_error,
                     fail, first_line, os_error_line, terminate_as_interrupt)

# subcommand -> one-line description
SUBCOMMANDS: dict[str, str] = {
    "train": "train an agent (default PO4NCPA) by interacting with the simulation",
    "evaluate": "evaluate a trained run and the baselines: po4ncpa evaluate run=<dir>",
    "report": "figures and report.md from a run or eval directory: po4ncpa report run=<dir>",
    "analyze": "what a trained policy does (rejection, step response, mean command): po4ncpa analyze run=<dir>",
    "inspect": "pupil, Lyot stop, PSFs, contrast and NCPA statistics before any training",
}


def usage() -> str:
    lines = ["usage: po4ncpa <subcommand> [overrides ...] [--help] [--cfg job] [-m]", "       po4ncpa --version",
             "", "subcommands:"]
    lines += [f"  {name:<9} {desc}" for name, desc in SUBCOMMANDS.items()]
    lines += ["", "Examples:", "  po4ncpa train coronagraph=svc ncpa=dynamic", "  po4ncpa evaluate run=outputs/train/svc_static/<time>",
              "  po4ncpa train --help"]
    return "\n".join(lines)


# Hydra flags after which the next argument is a value, not an override.
_FLAGS_WITH_VALUE = {"--config-path", "-cp", "--config-name", "-cn", "--config-dir", "-cd",
                     "--cfg", "-c", "--package", "-p", "--info", "-i", "--experimental-rerun"}
# Hydra flags that swap the config source or read a file (--experimental-rerun unpickles one): the
# configs come from the package and the site directories only.
_REFUSED_FLAGS = {"--config-path", "-cp", "--config-name", "-cn", "--config-dir", "-cd", "--experimental-rerun"}
# Flags for which no job runs, so nothing needs validating.
_NO_JOB_FLAGS = {"--help", "-h", "--hydra-help", "--version", "--info", "-i"}


#: Hydra's shell completion completes one application and installs itself for ``po4ncpa <one
#: subcommand>``, which bash cannot complete: po4ncpa has one application per subcommand.
_COMPLETION_FLAGS = ("--shell-completion", "-sc")
COMPLETION_REFUSED = ("shell completion is not offered: Hydra's completes one application and po4ncpa has one per "
                      "subcommand; `po4ncpa <subcommand> --help` lists its groups and keys")


def check_flags(args: Sequence[str]) -> None:
    """:class:`UserError` for a Hydra flag of :data:`_REFUSED_FLAGS` (also as ``--flag=value``) or
    shell completion."""
    for arg in args:
        name = arg.split("=", 1)[0]
        if name in _COMPLETION_FLAGS:
            raise UserError(COMPLETION_REFUSED)
        if name in _REFUSED_FLAGS:
            raise UserError(f"{name} is not accepted: po4ncpa reads its configs from the package and from site "
                            "configs (local=<name> in conf/local/ or $PO4NCPA_CONF_DIR/local/); choose a subcommand's "
                            "config with `po4ncpa <subcommand>`")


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
        raise ConfigError(first_line(exc)) from None
    base, variants, jobs = [], [], 1
    for i, ov in enumerate(parsed):
        if ov.is_sweep_override():
            values = list(itertools.islice(ov.sweep_string_iterator(), MAX_JOBS + 1))
            jobs *= len(values)
            if jobs > MAX_JOBS:
                raise ConfigError(f"{ov.input_line}: this multirun has more than {MAX_JOBS} jobs; at most {MAX_JOBS} "
                                  "(split the sweep into several multiruns)")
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


MODEL_SYSTEM = "agent.model_system."
OBSERVER = "agent.optical.observer."


def _check_added_keys(config_name: str, overrides: list[str], cfg) -> None:
    """``+key=value`` / ``++key=value`` must not bring in a key the config does not declare (nothing
    would read it: a misspelling). Hydra's own keys and config groups (``+experiment=...``) may."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    parsed = OverridesParser.create().parse_overrides(overrides)
    choices = OmegaConf.to_container(cfg.hydra.runtime.choices) if "hydra" in cfg else {}
    for i, ov in enumerate(parsed):
        key = ov.key_or_group
        if not (ov.is_add() or ov.is_force_add()) or key.startswith("hydra") or key in choices:
            continue
        base = compose(config_name, overrides[:i] + overrides[i + 1:])
        target, path = base, key
        if key.startswith(MODEL_SYSTEM) and "model_system" in base.agent:
            # agent.model_system.<key>: a controller's model system, whose keys are the system's own
            path = key.removeprefix(MODEL_SYSTEM)
        elif key.startswith(OBSERVER) and "optical" in base.agent:
            # agent.optical.observer.<key>: the optical-model agent's observer, agent=phase_diversity's keys
            target, path = agent_config("phase_diversity"), key.removeprefix(OBSERVER)
        if OmegaConf.select(target, path, default="__absent__") == "__absent__":
            guess = close_key(key, base) if target is base and path == key else None
            hint = f"did you mean {guess}? " if guess else ""
            raise ConfigError(f"{ov.input_line.split('=')[0]}: {key} is not a config key, so nothing would read it "
                              f"({hint}check its spelling; `po4ncpa <subcommand> --cfg job` lists them)")


def _asks_job_config(args: Sequence[str]) -> bool:
    """``--cfg job`` (``-c job``, ``--cfg=job``) among the arguments."""
    return any(a in ("--cfg", "-c") and b == "job" for a, b in zip(args, args[1:])) or "--cfg=job" in args


def _print_evaluation_config(overrides: list[str]) -> None:
    """``po4ncpa evaluate run=<run> --cfg job``: the config the evaluation will use (the run's
    system and agent with the evaluation's keys), not the defaults Hydra would print; exits."""
    from omegaconf import OmegaConf

    from .evaluation import evaluation_job, run_target

    try:
        composed = compose("evaluate", overrides, extra_checks=subcommand_checks("evaluate"))
        cfg = evaluation_job(run_target(composed), overrides, composed)[0]
    except (ConfigError, UserError) as exc:
        fail(str(exc))
    print(OmegaConf.to_yaml(cfg), end="")
    sys.exit(0)


def _print_reported_configs(overrides: list[str]) -> None:
    """``po4ncpa report run=<target> --cfg job``: the config of each evaluation the report reads
    (its system, agent and protocol) with the report's keys, one YAML document each; exits."""
    from omegaconf import OmegaConf

    from .commands.report import reported_configs

    try:
        pairs = reported_configs(compose("report", overrides, extra_checks=subcommand_checks("report")))
    except (ConfigError, UserError) as exc:
        fail(str(exc))
    print("\n---\n".join(f"# the evaluation {eval_dir}\n" + OmegaConf.to_yaml(c) for eval_dir, c in pairs), end="")
    sys.exit(0)


def _check_syntax(overrides: list[str]) -> None:
    """Each override parsed alone, so that one Hydra cannot read is named in its one line
    (Hydra's lexer says ``no viable alternative at input '[1,2'`` or ``LexerNoViableAltException``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    for override in overrides:
        try:
            parser.parse_override(override)
        except Exception as exc:  # Hydra's OverrideParseException, and the lexer's own
            reason = first_line(exc)
            why = "" if reason.endswith(override) or override in reason else f" ({reason})"
            raise ConfigError(f"{override!r} is not an override Hydra can read{why}: write key=value, and quote a value "
                              "that holds spaces, quotes, brackets or commas, e.g. 'telescope.name=\"My telescope\"'") \
                from None
        if not override.split("=", 1)[0].lstrip("+~"):
            raise ConfigError(f"{override!r} is not an override: it names no key (write key=value)")


def check_overrides(config_name: str, overrides: list[str], multirun: bool):
    """Compose and validate as the job will, the subcommand's own range checks included, every
    job of a sweep before the first starts; raises :class:`ConfigError` with one line. Returns
    the composed config of a single run (None for a multirun)."""
    from .io.resume import check_existing_run

    cfg = None
    extra = subcommand_checks(config_name)
    _check_syntax(overrides)
    variants = _expand_sweeps(overrides) if multirun else [overrides]
    if len(variants) > 20:
        print(f"po4ncpa: checking the {len(variants)} values of this multirun's sweeps before the first job starts",
              file=sys.stderr)
    for variant in variants:
        cfg = compose(config_name, variant, return_hydra_config=True, extra_checks=extra)
        _check_added_keys(config_name, variant, cfg)
        _check_hydra_targets(cfg)
        if config_name in ("train", "inspect"):  # evaluate and analyze check theirs once the run's system is known
            _check_system(config_name, cfg)
        if multirun:
            _check_job_dir_name(cfg)
            if config_name == "train":
                check_existing_run(cfg, multirun)
    return None if multirun else cfg


#: Where Hydra's own launchers and sweepers live (it refuses any other for these two).
HYDRA_PLUGIN_PREFIXES = ("hydra._internal.core_plugins.", "hydra_plugins.")


def _check_hydra_targets(cfg) -> None:
    """What Hydra instantiates (launcher, sweeper, callbacks) is of the kind it expects, before any
    job and without calling anything: a launcher or sweeper outside Hydra's plugin packages is
    refused by its name (not imported); a callback must import as a subclass of Hydra's
    ``Callback`` (``builtins.open``, ``os.system``, ``subprocess.Popen`` are not); no ``_target_``
    may sit deeper inside these nodes (Hydra instantiates recursively). One line naming the key."""
    import logging

    from hydra.experimental.callback import Callback
    from hydra.utils import get_class
    from omegaconf import OmegaConf

    hydra_cfg = OmegaConf.select(cfg, "hydra", default=None)
    if hydra_cfg is None:
        return
    nodes = [("hydra.launcher", hydra_cfg.get("launcher"), None), ("hydra.sweeper", hydra_cfg.get("sweeper"), None)]
    nodes += [(f"hydra.callbacks.{name}", node, Callback)
              for name, node in (OmegaConf.select(hydra_cfg, "callbacks", default=None) or {}).items()]
    for key, node, kind in nodes:
        if node is None:
            continue
        tree = OmegaConf.to_container(node, resolve=False)
        target = tree.pop("_target_", None) if isinstance(tree, dict) else None
        nested = _nested_target(tree)
        if nested:
            raise ConfigError(f"{key}.{nested}: a _target_ inside a Hydra {key.split('.')[1].rstrip('s')} is refused "
                              "(Hydra would call it)")
        if target is None:
            continue
        if kind is None:
            if not str(target).startswith(HYDRA_PLUGIN_PREFIXES):
                raise ConfigError(f"{key}._target_={target} is not one of Hydra's plugins (hydra_plugins.*): refused")
            continue
        quiet = logging.getLogger("hydra.utils")  # get_class logs its failures besides raising them
        level, quiet.level = quiet.level, logging.CRITICAL
        try:
            cls = get_class(str(target))
        except Exception as exc:  # Hydra wraps import errors and non-classes alike
            raise ConfigError(f"{key}._target_={target}: cannot be used ({' '.join(str(exc).split())})") from None
        finally:
            quiet.level = level
        if not issubclass(cls, kind):
            raise ConfigError(f"{key}._target_={target} is not a {kind.__module__}.{kind.__name__}: refused "
                              "(Hydra would call it)")


def _nested_target(tree, prefix: str = "") -> Optional[str]:
    """The dotted path of the first ``_target_`` inside ``tree`` (a plain container), or None."""
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else ()
    for k, v in items:
        path = f"{prefix}{k}"
        if k == "_target_":
            return path
        found = _nested_target(v, path + ".")
        if found:
            return found
    return None


def _check_system(config_name: str, cfg) -> None:
    """What a job would find wrong only after Hydra made its run directory, checked before: the
    memory it needs, an empty dark-hole region, the ``init=`` checkpoint's presence."""
    from pathlib import Path

    from omegaconf import OmegaConf

    from .config.sections import section
    from .metrics import dark_hole_region
    from .optics.system import OpticalSystem

    launcher = str(OmegaConf.select(cfg, "hydra.launcher._target_", default=""))
    if "slurm" not in launcher.lower():  # a cluster's job checks its own node (po4ncpa train does)
        check_memory(cfg, *((int(cfg.train.num_envs), "train.num_envs") if config_name == "train"
                            else (1, "one environment")))
    if cfg.reward.type == "dark_hole":
        dark_hole_region(OpticalSystem.from_config(cfg), section(cfg, "reward"))
    if config_name == "train" and cfg.get("init"):
        from .io.run_start import init_checkpoint

        init_checkpoint(Path(str(cfg.init)), str(cfg.train.init_checkpoint))


def _fixed_run_dir(cfg) -> Optional[str]:
    """A single training's run directory, if it is known before Hydra starts (not named after the
    time, which Hydra resolves again when the job starts)."""
    from omegaconf import OmegaConf

    raw = OmegaConf.to_container(cfg.hydra.run, resolve=False).get("dir")
    if not isinstance(raw, str) or "${now" in raw.replace(" ", ""):
        return None
    try:
        return str(OmegaConf.select(cfg, "hydra.run.dir", throw_on_resolution_failure=True))
    except Exception:  # a directory that needs run-time values: the job locks it itself
        return None


def _fixed_train_run_dir(cfg) -> Optional[str]:
    """``train.run_dir`` if it is set and known before Hydra starts (not a run-time value such as
    ``${hydra:runtime.output_dir}``, which the job checks itself)."""
    from omegaconf import OmegaConf

    try:
        value = OmegaConf.select(cfg, "train.run_dir", throw_on_resolution_failure=True)
    except Exception:  # a value that needs run-time values: the job checks the folder itself
        return None
    return None if value in (None, "") else str(value)


#: Longest file name most file systems allow, in bytes.
NAME_MAX = 255


def _check_job_dir_name(cfg) -> None:
    """A multirun's job directory is named after its overrides: refuse names the OS would not take."""
    from omegaconf import OmegaConf

    try:
        subdir = str(OmegaConf.select(cfg, "hydra.sweep.subdir", throw_on_resolution_failure=True))
    except Exception:  # names that need run-time values (job number, time): nothing to check
        return
    longest = max(subdir.split("/"), key=lambda part: len(part.encode()))
    if len(longest.encode()) > NAME_MAX:
        raise ConfigError(f"the job directories of this multirun would be named after {len(longest.encode())} bytes of "
                          f"overrides (the file system allows {NAME_MAX}): move fixed settings into a config file "
                          "(experiment=..., local=...) or name the jobs by number: 'hydra.sweep.subdir=${hydra.job.num}'")


def _submitit_job_line(text: str) -> str:
    """The one line of a failed submitit job: its own ``po4ncpa: error:`` line if it printed one."""
    prefix = "po4ncpa: error: "
    lines = [line.strip() for line in text.splitlines()]
    own = [line[len(prefix):] for line in lines if line.startswith(prefix)]
    job = next((line.split(" with path ")[0] for line in lines if line.startswith("Job ")), "a submitit job")
    if own:
        return f"{own[0]} ({job} of the sweep)"
    return f"{job} of the sweep failed without a message; see its log under the sweep's .submitit/ folder"


def _guard_hydra_os_errors() -> None:
    """Make OS errors in Hydra's own steps (creating the run directory, writing ``.hydra/`` and
    the log) one line too: Hydra would print a traceback. Wraps Hydra 1.3's ``run_and_report``."""
    try:
        from hydra._internal import utils as hydra_utils
    except ImportError:  # pragma: no cover - another Hydra layout: its own reporting stays
        return
    original = getattr(hydra_utils, "run_and_report", None)
    if original is None or getattr(original, "_po4ncpa_guard", False):
        return

    def run_and_report(func):
        def guarded():
            try:
                return func()
            except OSError as exc:
                fail(os_error_line(exc), EXIT_FAILURE)
            except Exception as exc:
                if type(exc).__name__ == "UncompletedJobError":  # a submitit job that exited
                    fail(_submitit_job_line(str(exc)), EXIT_FAILURE)
                raise

        return original(guarded)

    run_and_report._po4ncpa_guard = True
    hydra_utils.run_and_report = run_and_report


def subcommand_run(sub: str) -> Callable:
    """The ``run(cfg)`` of a subcommand, imported only when a job runs (``--help`` stays fast)."""
    if sub == "train":
        from .commands.train import run
    elif sub == "evaluate":
        from .commands.evaluate import run
    elif sub == "report":
        from .commands.report import run
    elif sub == "analyze":
        from .commands.analyze import run
    else:
        from .commands.inspect import run
    return run


def main(argv: Optional[Sequence[str]] = None) -> None:
    """The console script; Ctrl-C or SIGTERM at any moment ends it with one line and status 130."""
    try:
        os.getcwd()
    except OSError:  # checked before torch is imported: its MKL aborts the process without a cwd
        fail("the working directory no longer exists (deleted or unmounted): cd to an existing directory and rerun",
             EXIT_FAILURE)
    from .io.resume import release_claim

    try:
        with terminate_as_interrupt():  # SIGTERM (a scheduler's preemption) ends it as Ctrl-C does
            _main(argv)
    except KeyboardInterrupt:
        fail(INTERRUPTED, EXIT_INTERRUPT)
    finally:
        release_claim()  # main() may run again in this process (tests, scripts)


def _without_subcommand(args: list[str]) -> None:
    """``po4ncpa``, ``po4ncpa --help``, ``--version``, a shell-completion flag or an unknown
    subcommand: the usage, the version or one line; exits."""
    if args and args[0] in ("-h", "--help"):
        print(usage())
        sys.exit(0)
    if args and args[0] == "--version":
        from . import __version__

        print(f"po4ncpa {__version__}")
        sys.exit(0)
    if args and args[0] in _COMPLETION_FLAGS:
        fail(COMPLETION_REFUSED)
    if args:
        print(f"po4ncpa: error: unknown subcommand {args[0]!r}; choose one of: {', '.join(SUBCOMMANDS)}", file=sys.stderr)
    print(usage(), file=sys.stderr)
    sys.exit(EXIT_USAGE)


def _subcommand_help(sub: str) -> None:
    """``po4ncpa <sub> --help``, ours: the groups this subcommand reads, each key's documentation; exits."""
    from .config.help import help_text

    try:
        print(help_text(sub, SUBCOMMANDS[sub]))
    except BrokenPipeError:  # piped into `head`: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (ConfigError, UserError) as exc:  # e.g. a broken site config (conf/local/default.yaml)
        fail(str(exc))
    sys.exit(0)


def _main(argv: Optional[Sequence[str]] = None) -> None:
    from .io.resume import check_existing_run, claim_run_dir, expand_resume, release_claim
    from .io.run_dir import check_claimable, claim

    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in SUBCOMMANDS:
        _without_subcommand(args)
    sub, rest = args[0], args[1:]
    try:
        check_flags(rest)
    except UserError as exc:
        fail(str(exc))
    if "--help" in rest or "-h" in rest:
        _subcommand_help(sub)
    overrides, multirun, runs_job = split_overrides(rest)
    if sub == "evaluate" and not multirun and _asks_job_config(rest):
        _print_evaluation_config(overrides)
    if sub == "report" and not multirun and _asks_job_config(rest):
        _print_reported_configs(overrides)
    if sub == "train":
        try:
            rest = expand_resume(rest, overrides, multirun)
        except UserError as exc:
            fail(str(exc))
        overrides, multirun, runs_job = split_overrides(rest)
    if runs_job:
        try:
            cfg = check_overrides(sub, overrides, multirun)
            if sub == "train" and cfg is not None:
                # Lock the run directory first, then check the run in it: a second launch at a
                # directory in use is refused before Hydra rewrites its .hydra/.
                run_dir = _fixed_run_dir(cfg)
                own = _fixed_train_run_dir(cfg)
                if own is not None:  # the training's own folder: someone else's is refused before Hydra writes
                    check_claimable(own, hydra_started=False)
                if run_dir is not None:
                    claim_run_dir(run_dir)
                check_existing_run(cfg, multirun)
            figures_dir = _fixed_run_dir(cfg) if sub == "inspect" and cfg is not None else None
            if figures_dir is not None:
                claim(figures_dir, hydra_started=False, command="po4ncpa inspect")  # its figures go there
        except (ConfigError, UserError) as exc:
            release_claim()
            fail(str(exc))
        except OSError as exc:  # the run directory cannot be created (read-only, too long a name)
            release_claim()
            fail(os_error_line(exc), EXIT_FAILURE)

    unapplied = unapplied_site_default(sub, overrides)
    if unapplied is not None:  # it used to apply by itself: say so rather than change results silently
        print(f"po4ncpa: note: {unapplied} is not applied (a site config applies when named, local=default, "
              f"or from ${LOCAL_CONF_ENV}/local/)", file=sys.stderr)

    import hydra

    _guard_hydra_os_errors()
    # Site configs named by local= or in $PO4NCPA_CONF_DIR/local (compose() adds the same).
    rest = rest + with_local_searchpath(sub, overrides)[len(overrides):]
    sys.argv = [f"po4ncpa {sub}"] + rest
    app = hydra.main(config_path=f"pkg://{CONF_MODULE}", config_name=sub, version_base=HYDRA_VERSION_BASE)(
        exit_on_error(lambda cfg: subcommand_run(sub)(cfg)))
    try:
        app()
    except ValueError as exc:  # Hydra's own argument checks (e.g. -m with --cfg), raised before any job
        fail(first_line(exc) if str(exc).strip() else "invalid arguments")
    except BrokenPipeError:  # output piped into `head` and the like: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(EXIT_FAILURE)


if __name__ == "__main__":  # pragma: no cover
    main()
