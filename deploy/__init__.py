"""The wiring of gaitopt: the one ``gaitopt`` command line (``deploy.cli``), the local
front that runs a coordinator and its workers in one go (``deploy.local``: `gaitopt solve`),
the benchmarks that need both sides (``deploy.bench``), and beside this package the shell
scripts, units and container files that deploy them. deploy may import every package of
gaitopt; none of them imports deploy."""
