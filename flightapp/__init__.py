"""flightapp: language-targeted search-and-land for multirotors."""
