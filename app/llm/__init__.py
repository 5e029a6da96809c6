"""The LLM side of the product, outside the pure core: the settings (``settings``), the OpenAI-compatible planner
adapter (``planner``) and what each kind of endpoint is sent (``requests``), the lessons an endpoint taught it
(``adaptations``), the request budget shared by the processes of a host (``budget``), and the Retry-After reading
shared with the client (``retry``). Importing this package loads nothing; import its modules.
"""
