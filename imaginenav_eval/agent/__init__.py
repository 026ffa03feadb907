"""The ImagineNav++ agent: imagination -> nvs -> planner (with memory) -> controller, watched by the
detector; :mod:`imaginenav_eval.agent.agent` composes them in one loop. Shared types live in
:mod:`imaginenav_eval.agent.types`."""
