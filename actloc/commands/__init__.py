"""One module per `actloc` command; each has ``register(subparsers)`` and the function it runs."""
