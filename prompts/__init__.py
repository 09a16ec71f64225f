"""The prompt templates, as plain text files beside this one (see README.md here)."""

import re

# The scenes a request may name (`options.scene`); each is the file `scene_<name>.txt` here.
# The first is the default: the paper's own setting (household workspaces, ALFRED / AI2-THOR).
SCENES = ("household", "gridworld")
DEFAULT_SCENE = SCENES[0]

# What user text bound for a prompt may not hold (the API refuses it, the prompt builder escapes
# it): every character that ends a line for some reader (a tokenizer, str.splitlines) or drives a
# terminal: C0 (tab and newline included; ESC starts ANSI sequences), DEL, C1 (NEL, CSI) and the
# Unicode line and paragraph separators.
CONTROL_CHARS = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")

# The prompt variants a request may name (`options.prompt_variant`): paraphrase sets of Ψ_S, Ψ_C
# and the one-stage prompt. The first is the default, the paper's wording: the templates in this
# folder. Every other is the folder `variants/<name>/`, whose files replace those of the same name.
PROMPT_VARIANTS = ("paper", "plain", "checklist")
DEFAULT_VARIANT = PROMPT_VARIANTS[0]
