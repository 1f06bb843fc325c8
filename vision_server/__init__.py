"""vision_server."""
