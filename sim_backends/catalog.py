"""Backend catalogue: name -> "module:Class", imported only when a rig names it."""

BACKENDS: dict[str, str] = {}
