"""gaitopt.worker: the stateless service that leases jobs, evaluates them and returns results."""
