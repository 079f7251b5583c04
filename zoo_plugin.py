"""RL Zoo with sb3_conther registered: ``python zoo_plugin.py <command> ...``.

Commands: train, enjoy, record_video, plot_train, all_plots, plot_from_file. Every rl_zoo3 option
works; ``--algo conther`` is added; ``record_video`` renders offscreen (EGL) when there is no
display. Classes live in the installed package (``sb3_conther.zoo``), never here: this file runs
as ``__main__`` and would be pickled by value.
"""

from sb3_conther.zoo import main

if __name__ == "__main__":
    main()
