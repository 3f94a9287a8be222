"""odinseg.evaluation"""
