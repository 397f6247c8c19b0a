"""The protocol's steps that make the benchmark's results (docs/protocol.md): the recipe chosen on val, the learning curve,
and the release of the chosen run as the pretrained model with its fitted baselines. `actloc protocol ...` runs them."""
