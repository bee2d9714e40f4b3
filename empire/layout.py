"""The sizes every part of EMPIRE agrees on, in one place (paper, Method: a 5 s forecast of both
hands at 12 fps from the current frame; docs/DATA_SCHEMA.md, docs/WINDOWS.md).

    FPS            the windows' rate: frame f is f / FPS seconds after the observation
    HORIZON        the future frames the actor forecasts: 5 s at 12 fps
    WINDOW_FRAMES  a window's sampled frames: the current one (s_0) and the HORIZON future ones
    STATE_DIM      one hand's MANO state: wrist translation (3), wrist axis-angle (3), 15 finger
                   joints' axis-angle (45) (empire.hands.state)
"""

FPS = 12
HORIZON = 60
WINDOW_FRAMES = HORIZON + 1
STATE_DIM = 51
