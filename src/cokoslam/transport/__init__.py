"""Messages between agents and server, their wire format (safetensors + JSON header), and transports."""

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # the server's Zenoh endpoint unless `coko server --listen` says otherwise
