"""odinseg.train"""
