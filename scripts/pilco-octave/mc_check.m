% mc_check.m -- pilcod's check of one iteration of PILCO's own unicycle run
% (unicycle_octave.m) against Monte Carlo: how often does that iteration's
% policy fall on the plant, how often under PILCO's own GP model without the
% Gaussian approximation of the state distribution, and what did moment
% matching predict. pilcod's code; it calls PILCO's functions only.
%
% Environment: PILCO (package root), MAT (a workspace PILCO's
% applyController saved: unicycle_<j>_H67; Octave's save adds no .mat),
% NROLL (plant rollouts, default 50; 0 skips them), NPART (GP particles,
% default 100).
%
%   PILCO=/work/pilco-matlab MAT=/work/runs/pilco-octave/s1/unicycle_4_H67 \
%     nice -n 19 octave-cli scripts/pilco-octave/mc_check.m
%
% Plant: PILCO's rollout.m with the iteration's policy from x0 ~ N(mu0, S0)
% (its measurement noise, its stop rule); J = kept steps' costs + 1 per
% step lost to the stop rule (pilcod's actual cost-to-go).
% GP particles: x0 ~ N(mu0Sim, S0Sim) (the start distribution the policy
% was optimised for); each step the policy's saturated action at the
% particle (conCat(conlin, gSat) at zero variance), then the next state
% x + d with d drawn from the GP's latent prediction at that point (gp1 at
% zero input variance: mean and latent variance, no noise; as PILCO's
% propagate.m, whose policy also sees no added noise). A particle has
% fallen once |theta| or |psi_f| > pi/2; it then costs 1 a step.
% Moment matching: PILCO's M{j}, Sigma{j}; the largest over the horizon of
% the Gaussian marginal probability that |theta| > pi/2 or |psi_f| > pi/2
% (the larger of the two), and sum(fantasy.mean{j}(2:end)).

pilco = getenv('PILCO'); if isempty(pilco), pilco = '/work/pilco-matlab'; end
addpath(fullfile(pilco,'base'), fullfile(pilco,'util'), fullfile(pilco,'gp'), ...
  fullfile(pilco,'control'), fullfile(pilco,'loss'), ...
  fullfile(pilco,'scenarios','unicycle'));
matfile = getenv('MAT');
nroll = str2double(getenv('NROLL')); if isnan(nroll), nroll = 50; end
npart = str2double(getenv('NPART')); if isnan(npart), npart = 100; end
warning('off','all');
load(matfile);                       % PILCO's workspace after iteration j
it = j;
rand('seed', 1000+it); randn('seed', 1000+it);

% Plant rollouts
steps = zeros(1,nroll); J67 = zeros(1,nroll);
for r = 1:nroll
  [xr, yr, Lr] = rollout(gaussian(mu0, S0), policy, H, plant, cost);
  steps(r) = size(xr,1); J67(r) = sum(Lr) + H - steps(r);
end

% GP particles through PILCO's own model
D = length(dyno); ith = 8; ips = 10;       % theta, psi_f in dyno order
X = bsxfun(@plus, mu0Sim(:), chol(S0Sim)'*randn(D,npart));
fell = false(1,npart); Jp = zeros(1,npart);
for t = 1:H
  for p = 1:npart
    if fell(p), Jp(p) = Jp(p) + 1; continue; end
    xp = X(:,p);
    u = policy.fcn(policy, xp(poli), zeros(length(poli)));
    [m, s] = gp1(dynmodel, [xp(dyni); u], zeros(length(dyni)+length(u)));
    s = (s+s')/2; s = s + 1e-12*eye(D);
    xp(difi) = xp(difi) + m(difi) + chol(s(difi,difi))'*randn(length(difi),1);
    X(:,p) = xp;
    if abs(xp(ith)) > pi/2 || abs(xp(ips)) > pi/2
      fell(p) = true; Jp(p) = Jp(p) + 1;
    else
      Jp(p) = Jp(p) + loss_unicycle(cost, xp, zeros(D));
    end
  end
end

% Moment matching, as the run predicted it
pf = 0;
for t = 1:size(M{it},2)
  for k = [ith ips]
    sd = sqrt(Sigma{it}(k,k,t)); mk = M{it}(k,t);
    q = 0.5*erfc((pi/2 - mk)/(sqrt(2)*sd)) + 0.5*erfc((pi/2 + mk)/(sqrt(2)*sd));
    pf = max(pf, q);
  end
end

if nroll == 0, steps = H; J67 = NaN; end
fprintf(['MC-CHECK it %d n %d: plant fell %d/%d (median steps %d, J %.1f); ' ...
  'GP particles fell %d/%d (J %.1f); moment matching J %.1f, max P(fall) %.3f\n'], ...
  it, size(dynmodel.inputs,1), sum(steps < H), nroll, median(steps), mean(J67), ...
  sum(fell), npart, mean(Jp), sum(fantasy.mean{it}(2:end)), pf);
