"""The LLM side of the product, outside the pure core: the OpenAI-compatible planner adapter, the request budget
shared by the processes of a host, and the Retry-After reading shared with the client. Importing this package
loads nothing; import its modules.
"""
