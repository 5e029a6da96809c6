"""One router per module; ``app.service.api`` includes them."""
