"""Training agents on the jaxphal learning environments (PPO in equinox + optax)."""
