"""gaitopt.protocol: what crosses the wire and goes to disk: versioned messages, their byte
encoding, every Zenoh key expression, the one module that imports zenoh, and MCAP I/O."""
