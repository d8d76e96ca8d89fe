"""Attention-map rendering, Rerun recordings and the 3D explorer."""
