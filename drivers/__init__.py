"""Hardware interfaces (CiA 402 over CAN, ultrasound sources, OpenIGTLink), mocks and the simulated world."""
