"""A worker process whose problem cannot be built (a broken install, say): for the system test
that such a worker neither stalls nor changes a run. Usage: python broken_worker.py ENDPOINT ID"""
import socket
import sys

from protocol.session import StopFlag
from worker.service import Worker, WorkerConfig


def broken_factory(name, section, where):
    raise RuntimeError("this worker cannot build any problem (simulated broken install)")


if __name__ == "__main__":
    cfg = WorkerConfig(connect=(sys.argv[1],), worker_id=sys.argv[2], host=socket.gethostname())
    sys.exit(Worker(cfg, StopFlag(), broken_factory).run())
