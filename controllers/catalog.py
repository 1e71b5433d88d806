"""Controller catalogue: type name -> "module:Class", imported only when a rig names it."""

CONTROLLERS: dict[str, str] = {}
