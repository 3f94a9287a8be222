"""odinseg.geometry"""
