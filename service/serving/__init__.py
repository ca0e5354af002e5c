"""The request path between HTTP and the engine: admission, dispatch with deadlines, the dynamic
batcher, decoding and post-processing (pipeline), the loaded state, metrics and the service's threads."""
