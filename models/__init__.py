"""Reference backbone for DiffuVolume-edge: synthetic data, networks, training, export."""
