"""viresad: robust dynamic CPU provisioning for virtualized servers (Makridis et al., IEEE TSC)."""

__version__ = "0.1.0"
