"""Labels: waypoints and their viewpoint grid, localization against each sparsity level of the map,
sparsification, OMPL paths, and the challenge's images rendered and relocalized."""
