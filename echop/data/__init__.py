"""nuScenes planning data: VAD-style infos built through the devkit (``infos``) and the torch Dataset
with SSR's temporal queue (``dataset``). Works on real nuScenes and on ``echop synth`` output alike."""
