"""jaxrace: a JAX-accelerated, massively parallel F1TENTH racing and overtaking trainer."""

__version__ = "0.1.0"
