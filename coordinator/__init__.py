"""gaitopt.coordinator: the optimizer (ask/tell over one state value), the job server that
feeds it, checkpoints, status, and the `gaitopt` command line."""
