# One router, one coordinator, N workers on one container host (a test bed, or a single big
# machine). Not built or run by CI: no container engine runs on the project's machines.
# Secure by default, like the units: every service speaks TLS with the site mounted at
# /etc/gaitopt/site. Make it once beside this file, naming the router's service name:
#   gaitopt site init deploy/container/site --host router --host THIS_HOST
# (the image runs as user gaitopt: give that uid the site's files, keys 0600, e.g.
# `podman unshare chown -R UID deploy/container/site` with the uid of `id gaitopt` in the image)
#   podman compose -f deploy/container/compose.yaml up --build --scale worker=4
#   podman compose -f deploy/container/compose.yaml exec coordinator gaitopt status --site /etc/gaitopt/site --connect tls/router:7447
#   (status needs the admin certificate: the site mounted here has every role's)
# (docker compose takes the same file.) The run lives in the `runs` volume; `up` again
# resumes it (--start-or-resume). Workers on other hosts: --site DIR --connect tls/THIS_HOST:7447.
# Plain TCP only as an explicit opt-in on a trusted network: drop --site, use tcp/ endpoints
# and add --insecure to each command.
services:
  router:
    build: { context: ../.., dockerfile: deploy/container/Containerfile }
    image: gaitopt:latest
    # the Python router with the shipped zenohd config and the site's TLS + router access
    # control (zenohd itself: deploy/zenohd/, with the site's zenohd.json5)
    command: ["router", "--config", "/etc/zenohd/zenohd.json5", "--site", "/etc/gaitopt/site",
              "--listen", "tls/0.0.0.0:7447"]
    volumes: ["../zenohd/zenohd.json5:/etc/zenohd/zenohd.json5:ro", "./site:/etc/gaitopt/site:ro"]
    ports: ["7447:7447"]
  coordinator:
    image: gaitopt:latest
    depends_on: [router]
    command: ["coordinator", "--start-or-resume", "--config", "/etc/gaitopt/run.toml",
              "--run-dir", "/var/lib/gaitopt/run", "--site", "/etc/gaitopt/site",
              "--connect", "tls/router:7447", "--listen", "tls/127.0.0.1:7448"]
    volumes: ["../quick.toml:/etc/gaitopt/run.toml:ro", "runs:/var/lib/gaitopt", "./site:/etc/gaitopt/site:ro"]
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: on-failure
  worker:
    image: gaitopt:latest
    depends_on: [router]
    # one process per CPU the container may use; ids default to <container hostname>-<pid>
    command: ["worker", "--connect", "tls/router:7447", "--site", "/etc/gaitopt/site", "--processes", "0"]
    volumes: ["./site:/etc/gaitopt/site:ro"]
    stop_grace_period: 120s
    restart: always
    deploy: { replicas: 2 }
volumes:
  runs: {}
