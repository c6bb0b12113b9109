"""Pure functions of the StreamVGGT network: (params subtree, arrays) -> arrays."""
