"""OpenAPI examples of the request bodies (the bodies themselves are in ``app.api_models``)."""

from __future__ import annotations

EXAMPLE_INSTANCE = {
    "name": "two-robots",
    "grid": {"width": 5, "height": 5, "obstacles": [[2, 2]]},
    "horizon": 12,
    "agents": [
        {"id": "r0", "start": [0, 0], "pickups": [[1, 3]], "goal": [4, 4]},
        {"id": "r1", "start": [4, 0], "goal": [0, 4]},
    ],
}


SOLVE_EXAMPLES = {
    "preset": {
        "summary": "A preset of the paper, built-in planner",
        "value": {"preset": "hard", "seed": 3, "config": {"max_iterations": 5}},
    },
    "instance": {
        "summary": "An instance of your own",
        "value": {"instance": EXAMPLE_INSTANCE, "config": {"planner": "builtin", "detector": "exact", "repair": "cbs"}},
    },
    "llm": {
        "summary": "An OpenAI-compatible model (key and endpoint from the server's environment)",
        "value": {
            "preset": "medium",
            "seed": 1,
            "config": {"planner": "openai", "max_iterations": 3, "llm": {"model": "gpt-4o-mini", "temperature": 0.2}},
        },
    },
}


ANALYZE_EXAMPLES = {
    "with_instance": {
        "summary": "A joint plan with its instance (exact conflicts, success, detector scores)",
        "value": {
            "plans": {
                "r0": [
                    "move-N",
                    "move-N",
                    "move-N",
                    "move-E",
                    "pick-up",
                    "move-N",
                    "move-E",
                    "move-E",
                    "move-E",
                    "put-down",
                ],
                "r1": ["move-N", "move-N", "move-N", "move-N", "move-W", "move-W", "move-W", "move-W"],
            },
            "instance": EXAMPLE_INSTANCE,
            "params": {"gamma": 0.8, "epsilon": 0.1, "tau": 0.15, "seed": 0},
        },
    },
    "plans_only": {
        "summary": "Plans alone, as lists in agent order (tensor analysis only)",
        "value": {"plans": [["move-E", "move-E", "wait"], ["move-W", "wait", "move-N"]]},
    },
}
