"""`python -m fesexo` runs the command-line interface."""

from fesexo.cli import main

if __name__ == "__main__":
    main()
