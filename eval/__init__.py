"""rectify subpackage."""
