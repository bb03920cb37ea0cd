"""The EchoP model, one module per paper concept (in progress: backbone and deformable attention)."""
