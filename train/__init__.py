"""The bundled VTAM trainer and policy inference (see the trainer issue)."""
