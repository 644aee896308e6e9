"""The two-car racing environment (pure JAX), its wrappers, scripted drivers and adapters."""
from jaxrace.env.core import REWARD_TERMS, EnvConfig, EnvParams, EnvState, RaceEnv, RewardWeights

__all__ = ["REWARD_TERMS", "EnvConfig", "EnvParams", "EnvState", "RaceEnv", "RewardWeights"]
