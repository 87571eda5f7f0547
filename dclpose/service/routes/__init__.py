"""HTTP routes, one module per resource: pose, objects, health, metrics."""
