"""Configuration: composing the Hydra config tree (:mod:`.compose`) and checking it (:mod:`.checks`)."""

from ..errors import ConfigError
from .checks import validate
from .compose import CONF_MODULE, HYDRA_VERSION_BASE, compose, recorded_config, to_yaml

__all__ = ["CONF_MODULE", "HYDRA_VERSION_BASE", "ConfigError", "compose", "recorded_config", "to_yaml", "validate"]
