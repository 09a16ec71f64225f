"""`python -m trainer ...` is `alva train ...`."""

from .cli import app

if __name__ == "__main__":
    app(prog_name="alva train")
