"""vlndist: distributed actor-learner RL for vision-and-language navigation on graph environments."""

__version__ = "0.1.0"

ENV_ID = "vlndist/GraphNav-v0"


def _register_env() -> None:
    try:
        import gymnasium
    except ImportError:  # gymnasium is a dependency; without it only the env is unavailable
        return
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="vlndist.env.gym_env:GraphNavEnv")


_register_env()
