"""dmpc.messages"""
