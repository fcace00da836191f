"""salsa_core.io"""
