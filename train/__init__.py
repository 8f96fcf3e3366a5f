"""Training agents on the jaxphal learning environments (PPO in equinox + optax)."""

if __name__ != "jaxphal.train":  # the checkout's train/ is installed as jaxphal.train
    raise ImportError(f"import jaxphal.train, not {__name__} (one copy of every module)")
