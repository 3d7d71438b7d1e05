"""FastAPI policy server: heightmap in, best pick/place pose out."""
