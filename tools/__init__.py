"""The twip command line: thin commands over the packages."""
