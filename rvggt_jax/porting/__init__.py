"""The official checkpoint's formats, read and written without torch: the `.pth` zip
pickle reader (`torch_pickle`), the key table from its names to ours (`mapping`) and the
strict conversion (`convert`). The core loads a `.pth` through here (`checkpoint.load`);
`python -m weights_convert` is the command line over it."""
