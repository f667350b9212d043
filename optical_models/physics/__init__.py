"""The physics of the optical models: transfer functions, closed forms and published slab benchmarks."""
