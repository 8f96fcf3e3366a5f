"""jaxphal: a differentiable JAX simulator of a phalange moved by muscle-tendon units."""

import jax

jax.config.update("jax_enable_x64", True)

from ._params import MTU, Config, Controller, Drive, Joint, Options, Params, Path, Phalange  # noqa: E402
from ._solve import RESULTS, Trajectory, simulate, solve  # noqa: E402
