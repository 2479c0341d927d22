"""dmpc.agents"""
