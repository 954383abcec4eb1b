"""One router per resource of the inspector API."""
