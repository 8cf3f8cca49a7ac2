"""rltab."""
