"""The depthservo command line, benchmarks, record and replay."""
