#!/usr/bin/env python3
"""Write docs/foxglove/wasser.json, the Foxglove layout of a Wasser run (live or bag).

A 3-D panel (the scene and the robots' frames, fixed frame ``map``), plots of the
team's time series and the safety status table, on the topics that
``wasser run --foxglove`` serves and that every bag of ``wasser run`` carries
(:mod:`wasser_eval.foxglove_scene`).  Built with the Foxglove SDK's layout types, so
the file is what the app expects.  Usage: .venv/bin/python docs/foxglove/make_layout.py
"""
import pathlib

import foxglove.layouts as fl

OUT = pathlib.Path(__file__).resolve().parent / 'wasser.json'


def plot(title: str, *series) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=value, label=label) for value, label in series],
        show_legend=True, legend_display='top', x_axis_val='timestamp'))


def layout() -> fl.Layout:
    scene = fl.ThreeDeePanel(title='Team', config=fl.ThreeDeeConfig(
        fixed_frame='map', follow_tf='map',
        topics={'/wasser/scene': fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                '/wasser/markers': fl.BaseRendererRosMarkerTopicSettings(visible=False)}))
    plots = fl.SplitContainer(direction='column', items=[
        fl.SplitItem(content=plot('Consensus', ('/wasser/team.hcost', 'Hcost (eq. 22)'),
                                  ('/wasser/team.disagreement_all_pairs',
                                   'all-pairs disagreement'))),
        fl.SplitItem(content=plot('Connectivity and safety',
                                  ('/wasser/team.lambda2', 'lambda_2'),
                                  ('/wasser/team.min_pair_distance',
                                   'smallest pair distance [m]'),
                                  ('/wasser/team.qp_recoveries', 'QP recoveries'))),
        fl.SplitItem(content=plot('Speeds [m/s]', ('/wasser/team.speeds[:]', 'robot'))),
    ])
    table = fl.TablePanel(title='Safety status', config=fl.TableConfig(
        topic_path='/wasser/safety.robots'))
    return fl.Layout(content=fl.SplitContainer(direction='row', items=[
        fl.SplitItem(proportion=2, content=scene),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction='column', items=[
            fl.SplitItem(proportion=3, content=plots),
            fl.SplitItem(proportion=1, content=table)]))]))


def main():
    OUT.write_text(layout().to_json() + '\n')
    print(f'wrote {OUT}')


if __name__ == '__main__':
    main()
