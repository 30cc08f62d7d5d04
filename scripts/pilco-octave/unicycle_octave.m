% unicycle_octave.m -- headless driver for the PILCO MATLAB package's own
% unicycle scenario (scenarios/unicycle of UCL-SML/pilco-matlab) under GNU
% Octave. pilcod's code; it contains none of PILCO's. It does what PILCO's
% unicycle_learn.m does (settings_unicycle; 10 random rollouts at maxU/5;
% the Monte Carlo start distribution of the augmented state; N iterations
% of trainDynModel, learnPolicy, applyController), calling PILCO's own
% scripts and functions, and in addition
%   - skips PILCO's figures (OCTAVE_HEADLESS; see README.md);
%   - reseeds when SEED is not 1 (settings_unicycle seeds 1 itself) and
%     redraws the initial policy weights exactly as settings_unicycle does;
%   - appends one line per iteration to summary.tsv in OUT, and the random
%     rollouts to random.tsv;
%   - leaves PILCO's own per-iteration workspace dumps (applyController's
%     save: unicycle_<j>_H67, Octave binary format, no .mat suffix) in OUT;
%   - resumes: when OUT holds dumps, it loads the last one (the workspace
%     after iteration j0: data, model, policy, costs) and goes on with
%     iteration j0 + 1. Octave's dump has no random-number state, so the
%     generators are reseeded with 1000*SEED + j0: a resumed run is
%     reproducible but not the uninterrupted run's continuation draw for draw.
%
% Environment: PILCO (the package root, default /work/pilco-matlab),
% SEED (default 1), OUT (default pwd), NITER (default: settings' N = 40).
%
%   PILCO=/work/pilco-matlab SEED=1 OUT=/work/runs/pilco-octave/s1 \
%     nice -n 19 octave-cli scripts/pilco-octave/unicycle_octave.m

pilco = getenv('PILCO'); if isempty(pilco), pilco = '/work/pilco-matlab'; end
seed = str2double(getenv('SEED')); if isnan(seed), seed = 1; end
out = getenv('OUT'); if isempty(out), out = pwd; end
niter = str2double(getenv('NITER'));
addpath(fullfile(pilco,'base'), fullfile(pilco,'util'), fullfile(pilco,'gp'), ...
  fullfile(pilco,'control'), fullfile(pilco,'loss'), ...
  fullfile(pilco,'scenarios','unicycle'));
if ~exist(out,'dir'), mkdir(out); end
cd(out);
save_default_options('-binary');
OCTAVE_HEADLESS = 1;

settings_unicycle;                              % PILCO's settings (seeds 1)
if seed ~= 1                  % same order of draws as settings_unicycle.m
  rand('seed',seed); randn('seed',seed);
  policy.p.w = 1e-2*randn(length(policy.maxU),length(poli));
end
if ~isnan(niter), N = niter; end
basename = 'unicycle_';
fprintf('pilco-octave: seed %d, N %d, H %d, dt %g, out %s\n', seed, N, H, dt, out);

% Resume from the last workspace dump in OUT, if any.
resume = 0; dumps = dir(fullfile(out, sprintf('%s*_H%d', basename, H)));
for k = 1:numel(dumps)
  tok = regexp(dumps(k).name, ['^' basename '(\d+)_H\d+$'], 'tokens');
  if ~isempty(tok), resume = max(resume, str2double(tok{1}{1})); end
end
if resume > 0
  % The dump is the whole workspace of the run that wrote it: take all of
  % it but this run's own settings and the resume bookkeeping.
  ws = load(fullfile(out, sprintf('%s%d_H%d', basename, resume, H)));
  own = {'pilco', 'seed', 'out', 'niter', 'resume', 'dumps', 'k', 'tok', 'ws', 'own', 'f'};
  for f = fieldnames(ws)'
    if ~any(strcmp(f{1}, own)), eval([f{1} ' = ws.(f{1});']); end
  end
  clear ws f;
  if ~isnan(niter), N = niter; end
  OCTAVE_HEADLESS = 1;
  rand('seed', 1000*seed + resume); randn('seed', 1000*seed + resume);
  fprintf('pilco-octave: resumed after iteration %d from %s\n', resume, ...
    sprintf('%s%d_H%d', basename, resume, H));
else
  % 2. Initial J random rollouts (as unicycle_learn.m, without drawing)
  fr = fopen(fullfile(out,'random.tsv'),'w');
  fprintf(fr, 'rollout\tsteps\tcost\n');
  for jj = 1:J
    [xx, yy, realCost{jj}, latent{jj}] = ...
      rollout(gaussian(mu0, S0), struct('maxU',policy.maxU/5), H, plant, cost);
    x = [x; xx]; y = [y; yy];
    fprintf(fr, '%d\t%d\t%.4f\n', jj, size(xx,1), sum(realCost{jj}));
    fprintf('random rollout %d: %d steps, cost %.3f\n', jj, size(xx,1), sum(realCost{jj}));
  end
  fclose(fr);

  z(odei,:) = bsxfun(@plus, mu0, chol(S0)'*randn(length(odei),1000));
  for i = 1:size(z,2), z(augi,i) = plant.augment(z(:,i)'); end
  mu0Sim = mean(z,2); S0Sim = cov(z');
  mu0Sim(odei) = mu0; S0Sim(odei,odei) = S0;
  mu0Sim = mu0Sim(dyno); S0Sim = S0Sim(dyno,dyno); clear z i;

  % 3. Controlled learning, with one summary line per iteration.
  % steps: transitions kept before the stop rule (|theta| or |psi_f| > pi/2);
  % pred: sum(fantasy.mean{j}) over steps 0..H (PILCO's predicted cost
  % trajectory), predH: over steps 1..H (= value.m's J); actual:
  % sum(realCost), the costs of the kept steps; actual67: actual + one per
  % step lost to the stop rule; n: the transitions the model was trained on (pilcod's actual cost-to-go); up: the rollout
  % lasted all H steps; maxang: largest |theta|, |psi_f| of the rollout;
  % test: how many of applyController's 10 extra rollouts lasted H steps.
  fs = fopen(fullfile(out,'summary.tsv'),'a');
  fprintf(fs, ['it\tn\tsteps\tpred\tpredH\tactual\tactual67\tup\tmaxang' ...
    '\ttest_up\ttrain_s\tpolicy_s\tapply_s\n']);
  fclose(fs);
end
for j = resume+1:N
  t0 = tic; trainDynModel; t1 = toc(t0); nmod = size(dynmodel.inputs,1);
  learnPolicy; t2 = toc(t0);
  applyController; t3 = toc(t0);
  disp(['controlled trial # ' num2str(j)]);
  steps = size(xx,1);
  lat1 = latent{j};
  maxang = max(max(abs(lat1(:,[14 17]))));
  testUp = sum(cellfun(@(l) size(l,1)-1 >= HH, lat));
  row = [j, nmod, steps, sum(fantasy.mean{j}), sum(fantasy.mean{j}(2:end)), ...
    sum(realCost{J+j}), sum(realCost{J+j}) + (H - steps), steps >= H, maxang, ...
    testUp, t1, t2-t1, t3-t2];
  fs = fopen(fullfile(out,'summary.tsv'),'a');
  fprintf(fs, '%d\t%d\t%d\t%.3f\t%.3f\t%.3f\t%.3f\t%d\t%.3f\t%d\t%.0f\t%.0f\t%.0f\n', row);
  fclose(fs);
  fprintf(['PILCO-OCTAVE it %d n %d steps %d pred %.2f predH %.2f actual %.2f ' ...
    'actual67 %.2f up %d maxang %.3f test_up %d/10 train %.0fs policy %.0fs apply %.0fs\n'], row);
  fflush(stdout);
end
