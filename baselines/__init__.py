"""fgbench's detector zoo: one module per detector, each registering itself on import."""
