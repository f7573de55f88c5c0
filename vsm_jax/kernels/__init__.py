"""Pallas (Triton) and Mosaic GPU kernels of the field, configured by a frozen KernelConfig."""
