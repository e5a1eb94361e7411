"""hil tests"""
