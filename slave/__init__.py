"""Robot side: slave daemon with watchdog and the embedded UDP echo responder."""
