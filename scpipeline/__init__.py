"""scpipeline: analysis and replay pipeline for AV-human driver interaction studies."""

__version__ = "0.1.0"
