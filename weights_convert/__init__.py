"""The converter's command line, from the official StreamVGGT checkpoint to rvggt_jax
parameters, over `rvggt_jax.porting` (which the core loads a `.pth` through too).

`python -m weights_convert SRC DST` reads the official `.pth` (torch zip pickle, read
without torch by a restricted unpickler) or `.safetensors` file and writes a
`.safetensors` file with rvggt_jax names and the config in its metadata.
"""

from rvggt_jax.porting.convert import ConversionError, convert_file, load_official, read_checkpoint

__all__ = ["ConversionError", "convert_file", "load_official", "read_checkpoint"]
