"""Vendor mocap streams: per vendor a pure codec, an asyncio client and an emulated server."""
