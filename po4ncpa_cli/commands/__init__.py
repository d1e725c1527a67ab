"""The subcommands (``po4ncpa <name>``), each a ``run(cfg)`` that Hydra calls; the console script
(:mod:`po4ncpa_cli.cli`) and the Python API (:mod:`po4ncpa_cli.api`) call them."""

from __future__ import annotations


def subcommand_checks(config_name: str) -> list:
    """The range checks a subcommand's job adds to the common ones (``validate(cfg, extra)``):
    what the console script checks before Hydra starts, and the API before a job runs."""
    if config_name == "train":
        from ..agents.settings import AGENT_CHECKS

        return list(AGENT_CHECKS)
    if config_name == "evaluate":
        from ..evaluation import EXTRA_CHECKS

        return list(EXTRA_CHECKS)
    return []
