"""Networks: backbones, hierarchical feature transformer, heads. No file I/O here."""
