"""Bus drivers: the CAN protocol codec, end-to-end protection and transports."""
