"""The browser page (`vismpc serve`): click a designated pixel and its goal, or pick a keypoint goal,
press run and watch the closed loop live. See `vismpc.serve.app`."""

from vismpc.serve.app import Server, make_app, serve

__all__ = ["Server", "make_app", "serve"]
