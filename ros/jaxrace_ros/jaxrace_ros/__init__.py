"""ROS 2 node around the numpy car runtime (the jaxrace_car bundle): see node.py, docs/car.md."""
