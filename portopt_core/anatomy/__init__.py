"""The patient's anatomy from files: organ and skin meshes, and what is computed on them."""
