"""The core of the service, which knows no web framework: the request path (request_path.py) and its
vocabulary (endpoint.py), the endpoint families (endpoints/), the dynamic batcher (batcher.py,
lanes.py, engine_runner.py), preprocessing, the served models, metrics, traces and the access log.
The transports in service/api/ adapt it to HTTP, gRPC and the WebSocket."""
