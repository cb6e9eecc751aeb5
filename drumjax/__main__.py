"""``python -m drumjax``: the drumjax command."""

from .cli import console_main

console_main()
