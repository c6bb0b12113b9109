"""Attention kernels outside XLA's own code: the CPU kernel (`cpu_flash`: C++ built with
the machine's compiler on first use, cached, called through XLA's FFI) and the Pallas
kernels for GPU and TPU (`pallas_attention`). `nn.history_attention` calls them; what
`auto` picks among them is measured in `rvggt_jax.attention_choice`."""
