"""Inverse rendering: optimistix driving Dr.Jit renders through a JAX bridge."""
