"""The operator web page (issue #9): server-rendered Jinja2 pages, our own small vanilla
JavaScript in static/, no build step and nothing from the internet. See ``web_router``."""

from .router import web_router

__all__ = ["web_router"]
