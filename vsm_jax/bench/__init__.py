"""Benchmark building blocks that sit above training and evaluation: the paper's recipe in
PyTorch as a baseline (`torch_reference`), the end-to-end run from an empty directory to a
checkpoint (`e2e`), and the depth renderers' throughput (`render`)."""
