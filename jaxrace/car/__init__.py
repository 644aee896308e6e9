"""The numpy-only car runtime: policy file loader, observation builder, driver."""
from jaxrace.car.runtime import Driver, ObservationBuilder, Policy, PolicyFormatError

__all__ = ["Driver", "ObservationBuilder", "Policy", "PolicyFormatError"]
