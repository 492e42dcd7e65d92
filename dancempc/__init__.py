"""dancempc."""
