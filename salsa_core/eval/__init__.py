"""salsa_core.eval"""
