"""Thin UR5 client: capture and stitch depth, ask the policy server, move the arm."""
