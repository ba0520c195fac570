"""The plants: the dynamically extended kinematic bicycle, CarRacing as an lfbl plant, and the registry
of plant kinds a log can come from (``registry``)."""
