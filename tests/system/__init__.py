"""system tests"""
