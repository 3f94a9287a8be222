"""odinseg.inference"""
