"""firmware_proto package."""
