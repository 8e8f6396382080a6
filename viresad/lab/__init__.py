"""The lab: the paper's experiment on a simulated host and on a real two-tier testbed.

Nothing in the daemon core (loop, backends, filters, config, metrics) imports this package;
`viresad experiment` reaches it from the command line only (import contracts in pyproject).
"""
