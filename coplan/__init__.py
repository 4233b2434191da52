"""coplan: cooperative (V2X) trajectory prediction coupled with motion planning at intersections."""
__version__ = "0.1.0"
