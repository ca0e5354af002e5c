"""The HTTP layer: routers per endpoint family, their request/response schemas, middleware, body
parsing, and the one place where domain errors become HTTP answers (http_errors)."""
