"""The observation contract shared by the env (JAX) and the car (numpy): layout and builder."""
