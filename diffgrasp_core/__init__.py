"""DiffGrasp core: body model, geometry, representation, network, sampling (pure Python + torch;
never imports bpy)."""
__version__ = "0.1.0"
