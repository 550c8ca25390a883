"""CLI sub-commands, one module each; ``alwork.cli`` composes them."""
