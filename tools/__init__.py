"""The `nctf` command line: each module parses its arguments, calls the library, writes files."""
