# One router, one coordinator, N workers on one container host (a test bed, or a single big
# machine). Not built or run by CI: no container engine runs on the project's machines.
#   podman compose -f deploy/container/compose.yaml up --build --scale worker=4
#   podman compose -f deploy/container/compose.yaml exec coordinator gaitopt status --connect tcp/router:7447
# (docker compose takes the same file.) The run lives in the `runs` volume; `up` again
# resumes it (--start-or-resume). Workers on other hosts: --connect tcp/THIS_HOST:7447.
services:
  router:
    build: { context: ../.., dockerfile: deploy/container/Containerfile }
    image: gaitopt:latest
    # the Python router with the shipped zenohd config (zenohd itself: deploy/zenohd/)
    command: ["router", "--config", "/etc/zenohd/zenohd.json5", "--listen", "tcp/0.0.0.0:7447"]
    volumes: ["../zenohd/zenohd.json5:/etc/zenohd/zenohd.json5:ro"]
    ports: ["7447:7447"]
  coordinator:
    image: gaitopt:latest
    depends_on: [router]
    command: ["coordinator", "--start-or-resume", "--config", "/etc/gaitopt/run.toml",
              "--run-dir", "/var/lib/gaitopt/run",
              "--connect", "tcp/router:7447", "--listen", "tcp/127.0.0.1:7448"]
    volumes: ["../quick.toml:/etc/gaitopt/run.toml:ro", "runs:/var/lib/gaitopt"]
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: on-failure
  worker:
    image: gaitopt:latest
    depends_on: [router]
    # one process per CPU the container may use; ids default to <container hostname>-<pid>
    command: ["worker", "--connect", "tcp/router:7447", "--processes", "0"]
    stop_grace_period: 120s
    restart: always
    deploy: { replicas: 2 }
volumes:
  runs: {}
