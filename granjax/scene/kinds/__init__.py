"""The built-in scene kinds, each a package: ``couette`` (:mod:`.couette`: shear cells,
physics.md §1) and ``incline`` (:mod:`.incline`: inclined planes, physics.md §2). A package's
``__init__`` is its :class:`~granjax.scene.SceneKind` declaration, what the shared loader, the API
and the figures ask the registry for (it imports no JAX); its ``_model`` holds the model, plan and
result, imported when a scene of the kind is planned or fitted."""
