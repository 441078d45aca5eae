"""The model's outputs: trajectory recordings (MCAP for Foxglove), OpenSim export, the paper's
figures and table, and the command-line front of the model. Everything here may import the
physics core (``model``) and ``protocol.mcap``; nothing in the core imports this package."""
