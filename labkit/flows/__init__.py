"""The use cases, each put together once from the floors below: the command line and the
report call these, never the packages' parts in their own order."""
