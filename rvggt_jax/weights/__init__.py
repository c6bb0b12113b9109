"""The model trained here, shipped in the package: synthetic.safetensors and its MODEL_CARD.md."""
