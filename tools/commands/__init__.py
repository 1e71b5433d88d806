"""Sub-commands of the depthservo command line, one module each."""
