from evaluation.cli import app

app(prog_name="alva eval")
