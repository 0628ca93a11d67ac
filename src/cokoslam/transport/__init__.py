"""Messages between agents and server, their wire format (safetensors + JSON header), and transports."""
