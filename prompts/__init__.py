"""The prompt templates, as plain text files beside this one (see README.md here)."""
