"""dmpc.coordinator"""
