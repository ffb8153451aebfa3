"""The distributed side of the coordinator: render workers over ZeroMQ and
their local launch."""
