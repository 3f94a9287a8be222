"""odinseg.model"""
