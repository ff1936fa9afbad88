"""HTTP layer: routes and dependencies. Knows the core, never a model."""
