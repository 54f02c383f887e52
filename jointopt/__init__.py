"""jointopt: customized 3D-printed implants with curvature-constrained channels for HDR brachytherapy."""
__version__ = "0.1.0"
