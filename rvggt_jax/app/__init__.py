"""The end-user tool: frame sources, exports and the reconstruct pipeline."""

from rvggt_jax.errors import UserError

__all__ = ["UserError"]
