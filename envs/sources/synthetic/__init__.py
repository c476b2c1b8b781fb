"""Built-in procedural scenario generator (the default data source)."""
