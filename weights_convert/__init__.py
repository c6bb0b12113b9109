"""Converter from the official StreamVGGT checkpoint to rvggt_jax parameters.

`python -m weights_convert SRC DST` reads the official `.pth` (torch zip pickle, read
without torch by a restricted unpickler) or `.safetensors` file and writes a
`.safetensors` file with rvggt_jax names and the config in its metadata.
"""

from weights_convert.convert import ConversionError, convert_file, load_official, read_checkpoint

__all__ = ["ConversionError", "convert_file", "load_official", "read_checkpoint"]
