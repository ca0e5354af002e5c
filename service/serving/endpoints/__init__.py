"""The endpoint families, one object each over the request path (service/serving/endpoint.py)."""
