from alva.cli import app

app()
