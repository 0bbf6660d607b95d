"""tsma_ros: railway track stiffness from in-service bogie accelerations (TSMA)."""

__version__ = "0.1.0"
