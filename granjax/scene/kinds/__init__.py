"""The built-in scene kinds, each a :class:`~granjax.scene.SceneKind` declaration: ``couette``
(:mod:`.couette`: shear cells, physics.md §1) and ``incline`` (:mod:`.incline`: inclined planes,
physics.md §2). Their models, plans and results are :mod:`granjax.scene._couette` and
:mod:`granjax.scene._incline`; the declarations here are what the shared loader, the API and the
figures ask the registry for, and import no JAX."""
