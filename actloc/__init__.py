"""The `actloc` command line (`actloc ...` or `python -m actloc ...`): one module per command under commands/."""
