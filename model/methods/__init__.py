"""Methods that answer a LocMap: the registry and its contract, ActLoc's method and ``predict``, the
baselines and LWL's training, the fitted-baselines file, the shared map level, and the selection metric."""
