"""qsa_jax: differentiable Quaternionic Shape Analysis in JAX."""
import jax

# The library computes in float64 throughout (see README, "Precision").
jax.config.update("jax_enable_x64", True)
