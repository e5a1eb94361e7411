"""training tests"""
