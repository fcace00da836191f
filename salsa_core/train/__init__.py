"""salsa_core.train"""
